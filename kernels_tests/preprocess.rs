//! Image preprocessing against upstream: the committed Qwen goldens' raw images must give
//! their `pixel_values` and grids exactly (no resize there), and the resize fixture
//! (`golden/preprocess/qwen_resize.safetensors`, weights_tool/python/gen_preprocess_fixture.py)
//! checks the Pillow-exact bicubic resize and the whole pipeline with a resize.

use std::path::PathBuf;

use sgwam::golden::Golden;
use sgwam::model::qwen3_5::preprocess::*;
use sgwam::model::qwen3_5::prompt::ImageGrid;
use sgwam::pil_resize::{resize, Filter};
use sgwam::rgb_image::RgbImage;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn u8_image(g: &Golden, name: &str) -> RgbImage {
    let (s, v) = g.ints(name).unwrap();
    assert_eq!(s.len(), 3, "{name} {s:?}");
    RgbImage::new(s[0], s[1], v.into_iter().map(|x| x as u8).collect()).unwrap()
}

fn max_abs(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

#[test]
fn preprocess_reproduces_golden_pixel_values() {
    for case in ["tiny_f32", "tiny_bf16_two_images", "tiny_vheads"] {
        let dir = root().join("kernels_tests/golden/qwen3_5").join(case);
        let cfg = PreprocessConfig::from_file(&dir).unwrap();
        let g = Golden::open(&dir.join("golden.safetensors")).unwrap();
        let mut images = vec![];
        while g.has(&format!("images.{}", images.len())) {
            images.push(u8_image(&g, &format!("images.{}", images.len())));
        }
        let pv = preprocess_images(&images, &cfg).unwrap();
        let want = g.f32("pixel_values").unwrap();
        assert_eq!([pv.rows, pv.cols], [want.shape[0], want.shape[1]], "{case}");
        let (_, grid) = g.ints("image_grid_thw").unwrap();
        let got: Vec<i64> = pv.grids.iter().flat_map(|g| [g.t as i64, g.h as i64, g.w as i64]).collect();
        assert_eq!(got, grid, "{case}");
        let err = max_abs(&pv.data, want.f32().unwrap());
        assert_eq!(err, 0.0, "{case}: pixel_values differ by {err}");
    }
}

#[test]
fn resize_is_pillow_bicubic_bit_exact() {
    let g = Golden::open(&root().join("kernels_tests/golden/preprocess/qwen_resize.safetensors")).unwrap();
    let mut j = 0;
    while g.has(&format!("src.{j}")) {
        let src = u8_image(&g, &format!("src.{j}"));
        let want = u8_image(&g, &format!("pil.{j}"));
        let got = resize(&src, want.h, want.w, Filter::Bicubic).unwrap();
        let diff = got.data.iter().zip(&want.data).filter(|(a, b)| a != b).count();
        assert_eq!(diff, 0, "case {j}: {}×{} → {}×{}: {diff} bytes differ from Pillow", src.h, src.w, want.h, want.w);
        j += 1;
    }
    assert!(j >= 9);
}

#[test]
fn preprocess_with_resize_matches_the_upstream_processor() {
    let g = Golden::open(&root().join("kernels_tests/golden/preprocess/qwen_resize.safetensors")).unwrap();
    let cfg = PreprocessConfig {
        patch_size: 8,
        merge_size: 2,
        temporal_patch_size: 2,
        min_pixels: 256,
        max_pixels: 1024,
        image_mean: [0.5; 3],
        image_std: [0.5; 3],
        rescale_factor: 1.0 / 255.0,
        do_resize: true,
        do_rescale: true,
        do_normalize: true,
    };
    let src = u8_image(&g, "proc.src");
    let pv = preprocess_image(&src, &cfg).unwrap();
    let (_, grid) = g.ints("proc.image_grid_thw").unwrap();
    assert_eq!(pv.grids, vec![ImageGrid { t: grid[0] as usize, h: grid[1] as usize, w: grid[2] as usize }]);
    let want = g.f32("proc.pixel_values").unwrap();
    assert_eq!([pv.rows, pv.cols], [want.shape[0], want.shape[1]]);
    assert_eq!(max_abs(&pv.data, want.f32().unwrap()), 0.0);
}

#[test]
fn preprocess_config_errors_name_the_field() {
    let v: serde_json::Value = serde_json::json!({"patch_size": 16, "merge_size": 2, "temporal_patch_size": 2,
        "image_mean": [0.5, 0.5, 0.5], "size": {"shortest_edge": 1024, "longest_edge": 4096}});
    let e = PreprocessConfig::from_json(&v, "pp.json").unwrap_err().to_string();
    assert!(e.contains("image_std") && e.contains("pp.json"), "{e}");
    let mut v2 = v.clone();
    v2["image_std"] = serde_json::json!([0.5, 0.0, 0.5]);
    assert!(PreprocessConfig::from_json(&v2, "pp.json").is_err());
    let mut v3 = v;
    v3["image_std"] = serde_json::json!([0.5, 0.5, 0.5]);
    let c = PreprocessConfig::from_json(&v3, "pp.json").unwrap();
    assert_eq!((c.factor(), c.patch_dim(), c.min_pixels, c.max_pixels), (32, 1536, 1024, 4096));
    assert!(RgbImage::new(2, 2, vec![0; 11]).is_err());
    assert!(RgbImage::decode(b"not an image", "x.png").unwrap_err().to_string().contains("x.png"));
}

#[test]
fn decode_png_roundtrip() {
    let mut rng = sgwam::tensor::Rng::new(5);
    let (h, w) = (7usize, 9usize);
    let data: Vec<u8> = (0..h * w * 3).map(|_| rng.below(256) as u8).collect();
    let mut png = Vec::new();
    image::ImageEncoder::write_image(
        image::codecs::png::PngEncoder::new(&mut png),
        &data,
        w as u32,
        h as u32,
        image::ExtendedColorType::Rgb8,
    )
    .unwrap();
    let img = RgbImage::decode(&png, "mem.png").unwrap();
    assert_eq!((img.h, img.w), (h, w));
    assert_eq!(img.data, data);
}
