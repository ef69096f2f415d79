//! `sgwam-fuzz --write-seeds`: (re)writes the generated seeds of fuzz/corpus/ with the engine's
//! own writers — small valid files of each format, plus the edge cases a parser must still
//! accept (empty tensors, scalars, every dtype). Committed; rerun when a format changes.

use std::collections::BTreeMap;
use std::path::Path;

use sgwam::bundle::writer::{SafetensorsWriter, TensorMeta};
use sgwam::tensor::{DType, Rng};

fn put(dir: &Path, name: &str, bytes: &[u8]) {
    std::fs::create_dir_all(dir).expect("corpus dir");
    std::fs::write(dir.join(name), bytes).expect("seed");
}

fn safetensors(tensors: &[(&str, DType, Vec<usize>)], meta: &BTreeMap<String, String>, rng: &mut Rng) -> Vec<u8> {
    let path = std::env::temp_dir().join(format!("sgwam-fuzz-seed-{}.safetensors", std::process::id()));
    let metas = tensors.iter().map(|(n, d, s)| TensorMeta::new(*n, *d, s)).collect();
    let mut w = SafetensorsWriter::create(&path, metas, meta).expect("writer");
    for m in w.order().to_vec() {
        let n: usize = m.shape.iter().product();
        if n == 0 {
            continue; // nothing to write: the writer skips empty tensors itself
        }
        let vals: Vec<f32> = (0..n).map(|_| rng.normal() * 0.05).collect();
        let mut b = vec![];
        sgwam::bundle::writer::encode_f32(&vals, m.dtype, &mut b);
        w.write_tensor(&m.name, &b).expect("tensor");
    }
    w.finish().expect("finish");
    let b = std::fs::read(&path).expect("read back");
    let _ = std::fs::remove_file(&path);
    b
}

pub fn write_all(corpus: &Path) {
    let mut rng = Rng::new(16);
    let st = corpus.join("safetensors_header");
    put(
        &st,
        "mixed.safetensors",
        &safetensors(
            &[
                ("a.weight", DType::BF16, vec![16, 8]),
                ("a.bias", DType::F32, vec![16]),
                ("b", DType::F16, vec![2, 3, 4]),
                ("ids", DType::I32, vec![5]),
            ],
            &BTreeMap::from([("format".to_string(), "pt".to_string())]),
            &mut rng,
        ),
    );
    put(
        &st,
        "edge.safetensors",
        &safetensors(&[("scalar", DType::F32, vec![]), ("empty", DType::BF16, vec![0, 7])], &BTreeMap::new(), &mut rng),
    );
    let g = corpus.join("golden");
    put(&g, "floats.safetensors", &safetensors(&[("x", DType::F32, vec![2, 3]), ("y", DType::BF16, vec![4])], &BTreeMap::new(), &mut rng));
    put(
        &g,
        "ids.safetensors",
        &safetensors(&[("input_ids", DType::I32, vec![1, 6]), ("used_mask", DType::I32, vec![1])], &BTreeMap::new(), &mut rng),
    );

    let npy = corpus.join("npy");
    put(&npy, "f32_2x3.npy", &sgwam::npy::encode_f32(&[2, 3], &rng.normal_vec(6, 1.0)).expect("npy"));
    put(&npy, "i32_scalar.npy", &sgwam::npy::encode_i32(&[], &[7]).expect("npy"));
    put(&npy, "f32_empty.npy", &sgwam::npy::encode_f32(&[0, 4], &[]).expect("npy"));
    // a version 2.0 header with an f8 dtype, as numpy writes for long headers
    let dict = b"{'descr': '<f8', 'fortran_order': False, 'shape': (3,), }";
    let mut v2 = b"\x93NUMPY\x02\x00".to_vec();
    let pad = (64 - (12 + dict.len() + 1) % 64) % 64;
    v2.extend_from_slice(&((dict.len() + pad + 1) as u32).to_le_bytes());
    v2.extend_from_slice(dict);
    v2.extend(std::iter::repeat_n(b' ', pad));
    v2.push(b'\n');
    for x in [1.0f64, -2.5, 3.25] {
        v2.extend_from_slice(&x.to_le_bytes());
    }
    put(&npy, "f64_v2.npy", &v2);

    let img = corpus.join("observation_image");
    let (h, w) = (24u32, 40u32);
    let rgb = image::RgbImage::from_fn(w, h, |x, y| image::Rgb([(x * 6) as u8, (y * 10) as u8, ((x + y) * 3) as u8]));
    let mut png = std::io::Cursor::new(vec![]);
    rgb.write_to(&mut png, image::ImageFormat::Png).expect("png");
    put(&img, "rgb.png", png.get_ref());
    let gray = image::GrayImage::from_fn(w, h, |x, y| image::Luma([((x * y) % 256) as u8]));
    let mut gpng = std::io::Cursor::new(vec![]);
    gray.write_to(&mut gpng, image::ImageFormat::Png).expect("png");
    put(&img, "gray.png", gpng.get_ref());
    let mut jpg = vec![];
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpg, 85).encode_image(&rgb).expect("jpeg");
    put(&img, "rgb.jpg", &jpg);
    let mut gif = std::io::Cursor::new(vec![]);
    image::DynamicImage::ImageRgb8(rgb).write_to(&mut gif, image::ImageFormat::Gif).expect("gif");
    put(&img, "rgb.gif", gif.get_ref());
}
