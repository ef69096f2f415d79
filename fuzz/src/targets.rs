//! The fuzz targets: one per parser that reads outside data. Each takes arbitrary bytes and
//! must return (an `Ok` or a clear `Err`) without panicking, aborting or hanging. They have
//! the shape of libFuzzer's `fuzz_target!` bodies, so a cargo-fuzz harness can wrap them
//! unchanged where a nightly toolchain is available.

use std::path::{Path, PathBuf};

use sgwam::bundle::{Bundle, Component, LoadOptions};
use sgwam::golden::Golden;
use sgwam::model::qwen3_5::preprocess::{preprocess_image, PreprocessConfig};
use sgwam::rgb_image::RgbImage;

/// A fuzz target: its name (the corpus folder under fuzz/corpus/) and its body.
pub struct Target {
    pub name: &'static str,
    pub run: fn(&Scratch, &[u8]),
}

/// Every target.
pub const TARGETS: &[Target] = &[
    Target { name: "manifest", run: manifest },
    Target { name: "safetensors_header", run: safetensors_header },
    Target { name: "golden", run: golden },
    Target { name: "npy", run: npy },
    Target { name: "observation_image", run: observation_image },
    Target { name: "serve_message", run: serve_message },
];

/// Per-process working files: a random-init tiny bundle whose manifest the `manifest` target
/// replaces, and a file path for targets whose parser reads from disk.
pub struct Scratch {
    pub dir: PathBuf,
    pub bundle: PathBuf,
    pub file: PathBuf,
    pub preprocess: PreprocessConfig,
}

impl Scratch {
    pub fn new() -> Scratch {
        let dir = std::env::temp_dir().join(format!("sgwam-fuzz-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("scratch directory");
        let bundle = dir.join("bundle");
        let specs = sgwam::policy::params::param_specs("tiny").expect("tiny preset");
        let opts = sgwam::bundle::init::InitOptions { preset: "tiny".into(), progress_min_bytes: u64::MAX, ..Default::default() };
        sgwam::bundle::init::write_random_bundle(&bundle, &specs, &opts).expect("tiny bundle");
        let pre = specs.iter().find(|s| s.component == Component::Planner).and_then(|s| s.preprocessor.clone()).expect("preprocessor");
        let preprocess = PreprocessConfig::from_json(&pre, "tiny preprocessor").expect("tiny preprocessor");
        Scratch { file: dir.join("input.bin"), dir, bundle, preprocess }
    }

    /// The tiny bundle's own manifest (a seed of the `manifest` target).
    pub fn manifest(&self) -> Vec<u8> {
        std::fs::read(self.bundle.join(sgwam::bundle::MANIFEST_FILE)).expect("manifest")
    }

    fn write(&self, path: &Path, data: &[u8]) {
        std::fs::write(path, data).expect("scratch write");
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// `sgwam.json`: JSON, the manifest schema, field bounds, the model's parameter lists derived
/// from the (fuzzed) configs, tokenizer and file references.
fn manifest(s: &Scratch, data: &[u8]) {
    s.write(&s.bundle.join(sgwam::bundle::MANIFEST_FILE), data);
    let expect = |c: Component, cfg: &serde_json::Value| sgwam::policy::params::component_params(c, cfg);
    let _ = Bundle::load(&s.bundle, &LoadOptions { check_finite: false, expected: Some(&expect), allow_links_outside: false });
}

/// A safetensors file: our header check, the mmap loader, the dtype-relabel and NaN scans.
fn safetensors_header(s: &Scratch, data: &[u8]) {
    s.write(&s.file, data);
    if sgwam::bundle::validate::read_header(&s.file).is_ok() {
        let _ = sgwam::bundle::validate::dtype_mislabels(&s.file);
        let _ = sgwam::bundle::validate::scan_file_finite(&s.file, |_| {});
    }
    let mut store = sgwam::weights::WeightStore::new();
    if store.load_safetensors(&s.file).is_ok() {
        for (_, w) in store.iter() {
            let _ = w.to_f32();
        }
    }
}

/// A golden file and every accessor `sgwam verify` uses on it.
fn golden(_: &Scratch, data: &[u8]) {
    let Ok(g) = Golden::from_bytes(data, Path::new("fuzz.safetensors")) else { return };
    let names: Vec<String> = g.names().cloned().collect();
    for n in &names {
        let _ = g.shape(n);
        let _ = g.f32(n);
        let _ = g.ints(n);
        let _ = g.ids(n);
        let _ = g.scalar_int(n);
    }
}

/// `.npy` files.
fn npy(_: &Scratch, data: &[u8]) {
    let _ = sgwam::npy::decode(data);
}

/// A camera frame: strict PNG/JPEG/GIF decoding under the pixel limit, then the planner's
/// resize and patchify.
fn observation_image(s: &Scratch, data: &[u8]) {
    if let Ok(img) = RgbImage::decode(data, "fuzz image") {
        let _ = preprocess_image(&img, &s.preprocess);
    }
}

/// One `sgwam serve` request: the msgpack decoder and the observation parser the connection
/// runs on every message (keys, nesting, numpy arrays, dtypes, shapes, the resize).
fn serve_message(_: &Scratch, data: &[u8]) {
    use sgwam::serve::keys::KeyMap;
    use sgwam::serve::observation::{observation, Expect};
    let keys = KeyMap::new(&["image".into(), "wrist_image".into()], None, &[]).expect("default keys");
    let ex = Expect { keys: &keys, state_dim: 8, image_size: (32, 32) };
    let _ = sgwam::serve::protocol::decode(data).and_then(|v| observation(&v, &ex));
}

/// A LIBERO-style request as openpi-client encodes it (numpy arrays as `__ndarray__` maps).
pub fn serve_message_seed() -> Vec<u8> {
    use rmpv::Value;
    use sgwam::serve::protocol::{encode, map};
    let bin = |k: &str| Value::Binary(k.as_bytes().to_vec());
    let nd = |dtype: &str, shape: &[u64], data: Vec<u8>| {
        Value::Map(vec![
            (bin("__ndarray__"), Value::Boolean(true)),
            (bin("data"), Value::Binary(data)),
            (bin("dtype"), Value::from(dtype)),
            (bin("shape"), Value::Array(shape.iter().map(|&d| Value::from(d)).collect())),
        ])
    };
    let image = |h: u64, w: u64| nd("|u1", &[h, w, 3], (0..h * w * 3).map(|i| (i * 7 % 251) as u8).collect());
    let state: Vec<u8> = (0..8).flat_map(|i| (0.1 * i as f64 - 0.3).to_le_bytes()).collect();
    encode(&map(vec![
        ("observation/image", image(24, 40)),
        ("observation/wrist_image", image(32, 32)),
        ("observation/state", nd("<f8", &[8], state)),
        ("prompt", Value::from("put the bowl on the plate")),
    ]))
}
