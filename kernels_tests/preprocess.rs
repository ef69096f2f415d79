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

// ---- the VAE camera-frame path (src/policy/camera.rs) ------------------------------------------

const VAE_FRAME: &str = "kernels_tests/golden/preprocess/vae_frame";

fn vae_frame_golden() -> (Golden, serde_json::Value) {
    let g = Golden::open(&root().join(format!("{VAE_FRAME}.safetensors"))).unwrap();
    let meta = serde_json::from_str(&std::fs::read_to_string(root().join(format!("{VAE_FRAME}.json"))).unwrap()).unwrap();
    (g, meta)
}

/// The golden's camera frame, decoded from its PNG bytes.
fn golden_frame(g: &Golden, meta: &serde_json::Value) -> RgbImage {
    let (_, png) = g.ints("input_png").unwrap();
    let img = RgbImage::decode(&png.into_iter().map(|x| x as u8).collect::<Vec<_>>(), "input_png").unwrap();
    assert_eq!([img.h, img.w], [meta["frame_size"][0].as_u64().unwrap() as usize, meta["frame_size"][1].as_u64().unwrap() as usize]);
    assert!(img.data.iter().any(|&x| x != img.data[0]), "the golden frame is one colour");
    img
}

#[test]
fn pil_resize_lanczos_and_bilinear_are_pillow_bit_exact() {
    let (g, meta) = vae_frame_golden();
    let cases = meta["cases"].as_array().unwrap().len();
    assert!(cases >= 9);
    for (name, f) in [("lanczos", Filter::Lanczos), ("bilinear", Filter::Bilinear)] {
        for j in 0..cases {
            let src = u8_image(&g, &format!("src.{j}"));
            let want = u8_image(&g, &format!("{name}.{j}"));
            let got = resize(&src, want.h, want.w, f).unwrap();
            let diff = got.data.iter().zip(&want.data).filter(|(a, b)| a != b).count();
            assert_eq!(diff, 0, "{name} case {j}: {}×{} → {}×{}: {diff} bytes differ from Pillow", src.h, src.w, want.h, want.w);
        }
    }
    // Same size is the identity (Pillow returns a copy); a different filter gives other bytes.
    let src = u8_image(&g, "src.0");
    assert_eq!(resize(&src, src.h, src.w, Filter::Lanczos).unwrap(), src);
    let want = u8_image(&g, "lanczos.0");
    assert_ne!(resize(&src, want.h, want.w, Filter::Bicubic).unwrap(), want);
}

#[test]
fn vae_frame_matches_diffusers_video_processor() {
    use sgwam::bundle::{ResizeMode, VaeFrame};
    use sgwam::policy::camera;
    let (g, meta) = vae_frame_golden();
    let img = golden_frame(&g, &meta);
    let f: VaeFrame = serde_json::from_value(meta["vae_frame"].clone()).unwrap();
    assert_eq!(f, VaeFrame::default(), "the golden is made at the default vae_frame");
    let want = g.f32("default.pixel_values").unwrap();
    assert_eq!(want.shape, [1, 3, f.height, f.width]);
    let w = want.f32().unwrap();
    // u8-exact first: diffusers' values are 2·(u/255) − 1 of PIL's Lanczos bytes.
    let u8s = camera::resize_frame(&img, &f).unwrap();
    let hw = f.height * f.width;
    let pil: Vec<u8> = (0..hw * 3).map(|i| ((w[(i % 3) * hw + i / 3] + 1.0) * 127.5).round() as u8).collect();
    let diff = u8s.data.iter().zip(&pil).filter(|(a, b)| a != b).count();
    assert_eq!(diff, 0, "{diff} of {} resized bytes differ from PIL's Lanczos inside VideoProcessor.preprocess", pil.len());
    let got = camera::vae_input(&img, &f).unwrap();
    assert!(got.iter().all(|x| x.is_finite()));
    let err = max_abs(&got, w);
    eprintln!("vae frame {}×{} → {}×{}: max |sgwam − diffusers| = {err:e}", img.h, img.w, f.height, f.width);
    assert!(err <= 1e-6, "pixel values differ from diffusers by {err}");
    // crop / fill: the uint8 frames of VaeImageProcessor.resize, both aspect cases.
    for (mode, name) in [(ResizeMode::Crop, "crop"), (ResizeMode::Fill, "fill")] {
        for (j, t) in meta["mode_targets"].as_array().unwrap().iter().enumerate() {
            let want = u8_image(&g, &format!("{name}.{j}"));
            let fm = VaeFrame { height: t[0].as_u64().unwrap() as usize, width: t[1].as_u64().unwrap() as usize, resize_mode: mode, ..f };
            let got = camera::resize_frame(&img, &fm).unwrap();
            assert_eq!((got.h, got.w), (want.h, want.w));
            let diff = got.data.iter().zip(&want.data).filter(|(a, b)| a != b).count();
            assert_eq!(diff, 0, "resize_mode {name} to {}×{}: {diff} bytes differ from diffusers", want.h, want.w);
        }
    }
    // A bilinear stretch (close to the old path's triangle filter) is measurably not this.
    let stretched = sgwam::pil_resize::resize(&img, f.height, f.width, Filter::Bilinear).unwrap();
    assert!(max_abs(&camera::unit_range_chw(&stretched), w) > 1e-2);
}

/// The golden frame through the VAE encoder of the tiny bundle (re-created from its preset and
/// seed, weight file checked by CRC-32), on both backends, against diffusers' AutoencoderKLLTXVideo.
#[test]
fn vae_frame_latents_match_diffusers_on_both_backends() {
    use sgwam::backend::cpu::CpuBackend;
    use sgwam::backend::Backend;
    use sgwam::bundle::{Bundle, Component, LoadOptions, VaeFrame};
    use sgwam::model::ltx_vae::{LtxVae, LtxVaeConfig};
    let (g, meta) = vae_frame_golden();
    let img = golden_frame(&g, &meta);
    let b = &meta["bundle"];
    let dir = std::env::temp_dir().join(format!("sgwam-test-vae-frame-{}", std::process::id()));
    let preset = b["preset"].as_str().unwrap();
    let specs = sgwam::policy::params::param_specs(preset).unwrap();
    let opts =
        sgwam::bundle::init::InitOptions { preset: preset.into(), force: true, seed: b["seed"].as_u64().unwrap(), ..Default::default() };
    sgwam::bundle::init::write_random_bundle(&dir, &specs, &opts).unwrap();
    for (rel, want) in b["vae_weights"].as_object().unwrap() {
        let bytes = std::fs::read(dir.join(rel)).unwrap();
        let crc = crate::golden_e2e::crc32(&bytes);
        assert_eq!(
            (crc as u64, bytes.len() as u64),
            (want["crc32"].as_u64().unwrap(), want["bytes"].as_u64().unwrap()),
            "the Rust random init of {rel} drifted from the golden's; regenerate it (gen_vae_frame_golden.py)"
        );
    }
    let bundle = Bundle::load(&dir, &LoadOptions { check_finite: false, ..LoadOptions::default() }).unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    let vae = LtxVae::from_store(
        sgwam::model::config::parse::<LtxVaeConfig>(bundle.config(Component::Vae), "vae").unwrap(),
        bundle.store(Component::Vae).clone(),
    )
    .unwrap();
    // The golden is made at the default frame (sgwam-2b's), not the tiny preset's own.
    let f: VaeFrame = serde_json::from_value(meta["vae_frame"].clone()).unwrap();
    assert_eq!(f, VaeFrame::default());
    let x = sgwam::tensor::Tensor::new(&[1, 3, 1, f.height, f.width], sgwam::policy::camera::vae_input(&img, &f).unwrap()).unwrap();
    let want = g.f32("default.latents").unwrap();
    let backends: [(&dyn Backend, &str, f64); 2] = [(&CpuBackend, "cpu", 1e-4), (crate::harness::gpu(), "wgpu", 1e-3)];
    for (be, tag, tol) in backends {
        let z = vae.normalize(&sgwam::policy::vae::encode(&vae, be, &x).unwrap()).unwrap();
        assert_eq!(z.shape, want.shape, "{tag}");
        let s = sgwam::tensor::compare(z.f32().unwrap(), want.f32().unwrap());
        eprintln!("vae frame latents {tag}: max rel {:.2e} (nmse {:.1e})", s.max_rel, s.nmse);
        assert!(!s.non_finite && s.max_rel <= tol, "{tag}: latents of the golden frame vs diffusers: {s:?}");
    }
}
