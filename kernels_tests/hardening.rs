//! Bad input never takes the process down, never hangs and never turns into nonsense actions
//! (issue 16): one test per class — data loss in convert/init, absurd sizes and step counts,
//! unbounded work (FIFOs, huge images, long instructions), silent nonsense (guidance scale,
//! state far outside the statistics, truncated JPEG, relabelled dtypes, swapped tokenizers),
//! symlinks out of a bundle, verify on broken goldens, and output paths checked up front.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use sgwam::backend::cpu::CpuBackend;
use sgwam::bundle::validate::{dtype_mislabels, mislabel_in, read_header};
use sgwam::bundle::{Bundle, Component, LoadOptions};
use sgwam::golden::Report;
use sgwam::model::qwen3_5::preprocess::PreprocessConfig;
use sgwam::policy::guard::{activation_peak_bytes, check_actions, check_instruction, check_vision_patches};
use sgwam::policy::{InferOptions, Observation, Policy};
use sgwam::rgb_image::RgbImage;
use sgwam::tensor::{DType, Rng, Tensor};

use crate::bundle::Scratch;
use crate::weights_tool::{convert_args, p, tool, upstream_from};

/// Every file under `root` with its length and content hash.
fn tree_hashes(root: &Path) -> BTreeMap<PathBuf, (u64, u64)> {
    use std::hash::{Hash, Hasher};
    let mut out = BTreeMap::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let path = e.unwrap().path();
            if path.is_dir() {
                stack.push(path);
            } else {
                let b = std::fs::read(&path).unwrap();
                let mut h = std::collections::hash_map::DefaultHasher::new();
                b.hash(&mut h);
                out.insert(path.strip_prefix(root).unwrap().to_path_buf(), (b.len() as u64, h.finish()));
            }
        }
    }
    out
}

fn tiny(dir: &Path, seed: u64, extra: &[&str]) {
    let mut args = vec!["init", "--preset", "tiny", "--seed", if seed == 0 { "0" } else { "9" }, "--out", p(dir)];
    args.extend(extra);
    let (ok, _, e) = tool(&args);
    assert!(ok, "init failed: {e}");
}

fn run_tool(args: &[String]) -> (bool, String) {
    let (ok, _, e) = tool(&args.iter().map(String::as_str).collect::<Vec<_>>());
    (ok, e)
}

/// The issue's case: `convert --force` with `--out` at the diffusers repository root that
/// holds its own `text_encoder/` and `vae/` inputs deleted them. Now it is refused and every
/// input stays byte-identical; so do `--out` equal to an input and `--out` inside one.
#[test]
fn convert_force_never_touches_its_inputs() {
    let s = Scratch::new("hard_convert");
    let src = s.path().join("src");
    tiny(&src, 1, &[]);
    let up = s.path().join("up");
    upstream_from(&Bundle::open(&src).unwrap(), &up);
    let before = tree_hashes(&up);
    assert!(before.keys().any(|k| k.starts_with("repo/text_encoder")) && before.keys().any(|k| k.starts_with("repo/vae")));
    for (out, rel) in [(up.join("repo"), "is"), (up.clone(), "contains"), (up.join("repo/vae/bundle"), "lies inside")] {
        let mut args = convert_args(&up, &out);
        args.push("--force".into());
        let (ok, e) = run_tool(&args);
        assert!(!ok, "convert --force --out {} must be refused", out.display());
        assert!(e.contains(rel) && e.contains("the input"), "{e}");
        assert_eq!(tree_hashes(&up), before, "--out {}: the inputs changed", out.display());
    }
    // a symlink spelling of the repository root is the same directory
    let link = s.path().join("repo_link");
    std::os::unix::fs::symlink(up.join("repo"), &link).unwrap();
    let mut args = convert_args(&up, &link);
    args.push("--force".into());
    assert!(!run_tool(&args).0);
    assert_eq!(tree_hashes(&up), before);

    // --force replaces an existing bundle only when the new one is complete, and never a
    // directory that is not a bundle
    let out = s.path().join("out");
    assert!(run_tool(&convert_args(&up, &out)).0);
    let first = tree_hashes(&out);
    let other = s.path().join("not_a_bundle");
    std::fs::create_dir_all(other.join("vae")).unwrap();
    std::fs::write(other.join("vae/notes.txt"), "mine").unwrap();
    let mut a = convert_args(&up, &other);
    a.push("--force".into());
    let (ok, e) = run_tool(&a);
    assert!(!ok && e.contains("not a bundle"), "{e}");
    assert_eq!(std::fs::read_to_string(other.join("vae/notes.txt")).unwrap(), "mine");
    // a failing conversion (NaN in the heads) leaves the old bundle as it was
    let heads = up.join("heads.safetensors");
    let saved = std::fs::read(&heads).unwrap();
    let h = read_header(&heads).unwrap();
    let e0 = h.entries.iter().find(|e| e.dtype == "BF16").unwrap();
    let mut b = saved.clone();
    b[h.data_start + e0.begin..h.data_start + e0.begin + 2].copy_from_slice(&half::bf16::NAN.to_bits().to_le_bytes());
    std::fs::write(&heads, &b).unwrap();
    let mut a = convert_args(&up, &out);
    a.push("--force".into());
    let (ok, e) = run_tool(&a);
    assert!(!ok && e.contains("NaN/Inf"), "{e}");
    assert_eq!(tree_hashes(&out), first, "a failed --force conversion changed the existing bundle");
    std::fs::write(&heads, &saved).unwrap();
    assert!(run_tool(&a).0, "with valid inputs --force replaces the bundle");
    assert!(Bundle::open(&out).is_ok());
    let leftovers: Vec<_> = std::fs::read_dir(s.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .filter(|n| n.to_string_lossy().contains(".partial-"))
        .collect();
    assert!(leftovers.is_empty(), "staging directories left behind: {leftovers:?}");
}

#[test]
fn init_never_overwrites_its_spec_or_a_non_bundle() {
    let s = Scratch::new("hard_init");
    let spec = s.path().join("spec/spec.json");
    std::fs::create_dir_all(spec.parent().unwrap()).unwrap();
    std::fs::write(&spec, r#"{"components": {}}"#).unwrap();
    let (ok, _, e) = tool(&["init", "--spec", p(&spec), "--out", p(spec.parent().unwrap()), "--force"]);
    assert!(!ok && e.contains("the input --spec"), "{e}");
    assert_eq!(std::fs::read_to_string(&spec).unwrap(), r#"{"components": {}}"#);
    let home = s.path().join("home");
    std::fs::create_dir_all(home.join("planner")).unwrap();
    std::fs::write(home.join("planner/keep.txt"), "x").unwrap();
    let (ok, _, e) = tool(&["init", "--preset", "tiny", "--out", p(&home), "--force"]);
    assert!(!ok && e.contains("not a bundle"), "{e}");
    assert!(home.join("planner/keep.txt").is_file());
}

/// Writes a tiny bundle and edits its manifest.
fn tiny_edited(tag: &str, f: impl FnOnce(&mut serde_json::Value)) -> (Scratch, PathBuf) {
    let s = Scratch::new(tag);
    let dir = s.path().join("b");
    tiny(&dir, 0, &[]);
    let mpath = dir.join("sgwam.json");
    let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&mpath).unwrap()).unwrap();
    f(&mut v);
    std::fs::write(&mpath, serde_json::to_string_pretty(&v).unwrap()).unwrap();
    (s, dir)
}

fn full_load(dir: &Path) -> sgwam::Result<Bundle> {
    let expect = |c: Component, cfg: &serde_json::Value| sgwam::policy::params::component_params(c, cfg);
    Bundle::load(dir, &LoadOptions { check_finite: true, expected: Some(&expect), ..LoadOptions::default() })
}

/// Absurd sizes in an otherwise valid manifest are load errors naming the field and file (they
/// used to pass and then abort allocating); so is an absurd step count.
#[test]
fn absurd_manifest_sizes_are_load_errors() {
    type Edit = Box<dyn Fn(&mut serde_json::Value)>;
    let cases: Vec<(&str, Edit, &str)> = vec![
        (
            "horizon",
            Box::new(|v| v["components"]["wam"]["config"]["action_expert"]["action_horizon"] = 1_000_000_000u64.into()),
            "action_expert.action_horizon = 1000000000",
        ),
        (
            "layers",
            Box::new(|v| v["components"]["planner"]["config"]["text_config"]["num_hidden_layers"] = 4_000_000_000u64.into()),
            "text_config.num_hidden_layers = 4000000000",
        ),
        (
            "pixels",
            Box::new(|v| v["components"]["planner"]["preprocessor"]["size"]["shortest_edge"] = (1u64 << 40).into()),
            "preprocessor.size.shortest_edge",
        ),
        ("vae", Box::new(|v| v["components"]["vae"]["config"]["block_out_channels"][1] = (1u64 << 33).into()), "block_out_channels[1]"),
        ("steps", Box::new(|v| v["components"]["wam"]["config"]["sampler"]["num_steps"] = (1u64 << 62).into()), "SGWAM_MAX_STEPS"),
        ("guidance", Box::new(|v| v["components"]["wam"]["config"]["sampler"]["guidance_scale"] = 1e27.into()), "guidance scale"),
        ("cameras", Box::new(|v| v["cameras"] = (0..100).map(|i| format!("c{i}")).collect::<Vec<_>>().into()), "100 views"),
    ];
    for (tag, f, want) in cases {
        let (_s, dir) = tiny_edited(&format!("hard_size_{tag}"), f);
        let t = Instant::now();
        let e = full_load(&dir).unwrap_err().to_string();
        assert!(e.contains(want) && e.contains("sgwam.json"), "{tag}: {e}");
        assert!(t.elapsed() < Duration::from_secs(30), "{tag}: load took {:?}", t.elapsed());
        let (ok, _, e) = tool(&["inspect", p(&dir), "--check"]);
        assert!(!ok && e.contains(want), "inspect --check {tag}: {e}");
    }
    for n in [usize::MAX, 1 << 40] {
        let e = sgwam::sampler::action_sigmas(n, 5.0).unwrap_err().to_string();
        assert!(e.contains("SGWAM_MAX_STEPS"), "{e}");
        assert!(sgwam::sampler::FlowMatchConfig::ltx_video().sigmas(n, 100).is_err());
    }
}

/// Inputs that could block or grow without bound: a FIFO or a device as the image, a huge
/// image header, a long instruction; each is refused quickly.
#[test]
fn unbounded_inputs_are_refused_quickly() {
    let s = Scratch::new("hard_unbounded");
    let fifo = s.path().join("cam.png");
    assert!(std::process::Command::new("mkfifo").arg(&fifo).status().unwrap().success(), "mkfifo");
    let t = Instant::now();
    for path in [fifo.as_path(), Path::new("/dev/zero"), Path::new("/dev/urandom")] {
        let e = RgbImage::open(path).unwrap_err().to_string();
        assert!(e.contains("not a regular file"), "{e}");
    }
    assert!(t.elapsed() < Duration::from_secs(5));
    // a PNG whose header announces 100000 × 100000 pixels: refused before any allocation
    let e = RgbImage::decode(&png_header_only(100_000, 100_000), "cam").unwrap_err().to_string();
    assert!(e.contains("SGWAM_MAX_IMAGE_PIXELS"), "{e}");
    // a very long instruction: refused on its byte length before any tokenizer sees it
    let long = "a".repeat(1 << 20);
    let t = Instant::now();
    let e = check_instruction(&long, |_| panic!("tokenized"), |_| panic!("tokenized"), 128).unwrap_err().to_string();
    assert!(e.contains("SGWAM_MAX_INSTRUCTION_BYTES") && t.elapsed() < Duration::from_secs(1), "{e}");
    // too many T5 tokens for what T5 reads: an error, not a silent cut
    let e = check_instruction("put it there", |_| Ok(3), |_| Ok(200), 128).unwrap_err().to_string();
    assert!(e.contains("at most 127"), "{e}");
    // a large camera frame: the planner's vision patches are bounded
    let pre =
        PreprocessConfig::from_json(&sgwam::policy::params::param_specs("tiny").unwrap()[0].preprocessor.clone().unwrap(), "tiny").unwrap();
    assert!(check_vision_patches("view", 720, 1280, &pre).is_ok());
    let e = check_vision_patches("view", 8000, 8000, &pre).unwrap_err().to_string();
    assert!(e.contains("SGWAM_MAX_VISION_PATCHES") && e.contains("8000×8000"), "{e}");
}

/// A PNG signature, an IHDR chunk for a `w × h` RGB image, an empty IDAT and IEND (CRCs right).
fn png_header_only(w: u32, h: u32) -> Vec<u8> {
    fn crc32(b: &[u8]) -> u32 {
        let mut c = 0xFFFF_FFFFu32;
        for &x in b {
            c ^= x as u32;
            for _ in 0..8 {
                c = if c & 1 != 0 { 0xEDB8_8320 ^ (c >> 1) } else { c >> 1 };
            }
        }
        !c
    }
    let mut ihdr = b"IHDR".to_vec();
    ihdr.extend_from_slice(&w.to_be_bytes());
    ihdr.extend_from_slice(&h.to_be_bytes());
    ihdr.extend_from_slice(&[8, 2, 0, 0, 0]);
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    for chunk in [ihdr, b"IDAT".to_vec(), b"IEND".to_vec()] {
        out.extend_from_slice(&(chunk.len() as u32 - 4).to_be_bytes());
        out.extend_from_slice(&chunk);
        out.extend_from_slice(&crc32(&chunk).to_be_bytes());
    }
    out
}

fn random_image(h: usize, w: usize, seed: u64) -> RgbImage {
    let mut rng = Rng::new(seed);
    // smooth content, as a camera sees it (random noise compresses badly and decodes oddly)
    let data = (0..h * w * 3).map(|i| ((i / 3 % w) * 255 / w) as u8 ^ (rng.below(16) as u8)).collect();
    RgbImage::new(h, w, data).unwrap()
}

/// Truncated or corrupted JPEG and PNG files are errors; the intact ones decode.
#[test]
fn truncated_and_corrupted_images_are_errors() {
    let img = random_image(64, 96, 3);
    let buf = image::RgbImage::from_raw(96, 64, img.data.clone()).unwrap();
    let mut jpeg = vec![];
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 90).encode_image(&buf).unwrap();
    let mut png = vec![];
    image::codecs::png::PngEncoder::new(&mut png).write_image(&img.data, 96, 64, image::ExtendedColorType::Rgb8).unwrap();
    use image::ImageEncoder;
    let ok = RgbImage::decode(&jpeg, "jpeg").unwrap();
    assert_eq!((ok.h, ok.w), (64, 96));
    assert_eq!(RgbImage::decode(&png, "png").unwrap(), img);
    for frac in [0.3, 0.6, 0.9] {
        let cut = (jpeg.len() as f64 * frac) as usize;
        let e = RgbImage::decode(&jpeg[..cut], "cut.jpg").unwrap_err().to_string();
        assert!(e.contains("cut.jpg"), "{e}");
        let cut = (png.len() as f64 * frac) as usize;
        assert!(RgbImage::decode(&png[..cut], "cut.png").is_err(), "a PNG cut at {frac} decoded");
    }
    // a flipped byte inside the PNG data fails its CRC
    let mut bad = png.clone();
    let n = bad.len();
    bad[n / 2] ^= 0x55;
    assert!(RgbImage::decode(&bad, "crc.png").is_err(), "a PNG with a bad CRC decoded");
    // corruptions a decoder can tell: stray markers in the scan, a broken header
    let sos = jpeg.windows(2).position(|w| w == [0xFF, 0xDA]).unwrap();
    type Corrupt = Box<dyn Fn(&mut Vec<u8>)>;
    let corruptions: Vec<(&str, Corrupt)> = vec![
        (
            "rst markers",
            Box::new(move |b: &mut Vec<u8>| (sos + 40..b.len() - 4).step_by(17).for_each(|i| b[i..i + 2].copy_from_slice(&[0xFF, 0xD3]))),
        ),
        (
            "dht markers",
            Box::new(move |b: &mut Vec<u8>| (sos + 40..b.len() - 4).step_by(97).for_each(|i| b[i..i + 2].copy_from_slice(&[0xFF, 0xC4]))),
        ),
        (
            "zeroed block",
            Box::new(|b: &mut Vec<u8>| {
                let m = b.len() / 2;
                b[m..m + 64].fill(0)
            }),
        ),
        ("xor", Box::new(move |b: &mut Vec<u8>| (sos + 20..b.len() - 4).step_by(31).for_each(|i| b[i] ^= 0xA5))),
        ("bad sos", Box::new(move |b: &mut Vec<u8>| b[sos + 2..sos + 6].fill(0xFF))),
        (
            "cut then eoi",
            Box::new(|b: &mut Vec<u8>| {
                b.truncate(b.len() / 2);
                b.extend_from_slice(&[0xFF, 0xD9])
            }),
        ),
    ];
    let mut caught = vec![];
    for (name, f) in &corruptions {
        let mut bad = jpeg.clone();
        f(&mut bad);
        let r = RgbImage::decode(&bad, name);
        eprintln!("jpeg corruption {name}: {}", if r.is_err() { "error" } else { "decoded" });
        if r.is_err() {
            caught.push(*name);
        }
    }
    // a zeroed block, restart markers or a cut scan closed by a new EOI still decode: entropy
    // data has no checksum, so those cannot be told from a real picture (docs/limits.md)
    for want in ["dht markers", "xor", "bad sos"] {
        assert!(caught.contains(&want), "{want} not caught (caught {caught:?})");
    }
    assert!(RgbImage::decode(b"not an image at all", "x").is_err());
}

/// bf16 data relabelled F16 (and f16 relabelled BF16) is detected; real f16 and bf16 bundles
/// load clean.
#[test]
fn relabelled_dtypes_are_detected() {
    let s = Scratch::new("hard_dtype");
    let b16 = s.path().join("bf16");
    tiny(&b16, 0, &[]);
    let f16 = s.path().join("f16");
    tiny(&f16, 0, &["--dtype", "f16"]);
    assert!(full_load(&f16).is_ok(), "a genuine f16 bundle must load");
    for c in Component::ALL {
        let file = b16.join(format!("{}/model.safetensors", c.name()));
        assert!(dtype_mislabels(&file).unwrap().is_empty(), "false positive in genuine bf16 {c}");
    }
    // relabel: the same bytes, BF16 → F16 in the header (same size, so offsets stay valid)
    let file = b16.join("wam/model.safetensors");
    let mut bytes = std::fs::read(&file).unwrap();
    let hlen = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header = String::from_utf8(bytes[8..8 + hlen].to_vec()).unwrap().replace("\"BF16\"", "\"F16\" ");
    bytes[8..8 + hlen].copy_from_slice(header.as_bytes());
    std::fs::write(&file, &bytes).unwrap();
    let e = full_load(&b16).unwrap_err().to_string();
    assert!(e.contains("relabelled f16"), "{e}");
    // the other way round on synthetic data: N(0, 0.02) f16 values labelled BF16
    let mut rng = Rng::new(5);
    let f16_bytes: Vec<u8> = (0..4096).flat_map(|_| half::f16::from_f32(rng.normal() * 0.02).to_le_bytes()).collect();
    assert!(mislabel_in(&f16_bytes, DType::BF16).is_some());
    assert!(mislabel_in(&f16_bytes, DType::F16).is_none());
    let bf16_bytes: Vec<u8> = (0..4096).flat_map(|_| half::bf16::from_f32(rng.normal() * 0.02).to_le_bytes()).collect();
    assert!(mislabel_in(&bf16_bytes, DType::F16).is_some());
    assert!(mislabel_in(&bf16_bytes, DType::BF16).is_none());
    // norm scales near 1 stay undecided rather than false positives
    let ones: Vec<u8> = (0..4096).flat_map(|_| half::f16::from_f32(1.0 + rng.normal() * 0.1).to_le_bytes()).collect();
    assert!(mislabel_in(&ones, DType::F16).is_none());
}

/// The planner's tokenizer as T5's (and the other way round) is a load error.
#[test]
fn swapped_tokenizers_are_refused() {
    for (from, to, want) in [("planner", "text_encoder", "it is the planner's"), ("text_encoder", "planner", "not Qwen3.5's")] {
        let (_s, dir) = tiny_edited(&format!("hard_tok_{to}"), |_| {});
        std::fs::copy(dir.join(format!("{from}/tokenizer.json")), dir.join(format!("{to}/tokenizer.json"))).unwrap();
        let e = Bundle::open(&dir).unwrap_err().to_string();
        assert!(e.contains(want) && e.contains(to), "{e}");
    }
    // the tokenizer loaders check too (a bundle loaded past the manifest check, a checkpoint)
    let (_s, dir) = tiny_edited("hard_tok_loaders", |_| {});
    let b = Bundle::open(&dir).unwrap();
    let t5_cfg: sgwam::model::t5::T5Config = sgwam::model::config::parse(b.config(Component::TextEncoder), "t5").unwrap();
    let e = sgwam::model::t5::T5Tokenizer::from_file(&dir.join("planner/tokenizer.json"), &t5_cfg).err().unwrap().to_string();
    assert!(e.contains("planner's tokenizer"), "{e}");
    let e = sgwam::model::qwen3_5::tokenizer::QwenTokenizer::from_file(&dir.join("text_encoder/tokenizer.json")).err().unwrap().to_string();
    assert!(e.contains("<|im_start|>"), "{e}");
}

/// A symlink inside the bundle that leads out of it is refused unless explicitly allowed.
#[test]
fn symlinks_out_of_the_bundle_are_refused() {
    let (s, dir) = tiny_edited("hard_links", |_| {});
    let outside = s.path().join("elsewhere.json");
    std::fs::rename(dir.join("text_encoder/tokenizer.json"), &outside).unwrap();
    std::os::unix::fs::symlink(&outside, dir.join("text_encoder/tokenizer.json")).unwrap();
    let opts = LoadOptions { allow_links_outside: false, ..LoadOptions::default() };
    let e = Bundle::load(&dir, &opts).unwrap_err().to_string();
    assert!(e.contains("outside the bundle directory") && e.contains("SGWAM_ALLOW_LINKS_OUTSIDE_BUNDLE"), "{e}");
    let (ok, _, e) = tool(&["inspect", p(&dir)]);
    assert!(!ok && e.contains("outside the bundle"), "{e}");
    assert!(Bundle::load(&dir, &LoadOptions { allow_links_outside: true, ..opts }).is_ok());
    assert!(tool(&["inspect", p(&dir), "--allow-links-outside"]).0);
    // a link that stays inside the bundle is fine
    std::fs::copy(&outside, dir.join("text_encoder/real.json")).unwrap();
    std::fs::remove_file(dir.join("text_encoder/tokenizer.json")).unwrap();
    std::os::unix::fs::symlink("real.json", dir.join("text_encoder/tokenizer.json")).unwrap();
    assert!(Bundle::load(&dir, &opts).is_ok());
}

/// verify: a NaN in the golden (or the output) fails with a message saying so, a wrong shape
/// with the same element count is an error, `--tol` is validated.
#[test]
fn verify_fails_on_broken_goldens() {
    let mut rng = Rng::new(9);
    let want: Vec<f32> = rng.normal_vec(24, 1.0);
    let mut r = Report::new("c", "cpu", 1e-4);
    r.compare_flat("ok", &want, &[2, 12], &Tensor::new(&[2, 12], want.clone()).unwrap()).unwrap();
    assert!(r.passed());
    let mut nan = want.clone();
    nan[5] = f32::NAN;
    r.compare_flat("nan_golden", &want, &[2, 12], &Tensor::new(&[2, 12], nan.clone()).unwrap()).unwrap();
    r.compare_flat("nan_output", &nan, &[2, 12], &Tensor::new(&[2, 12], want.clone()).unwrap()).unwrap();
    assert!(!r.passed());
    let s = r.failure_summary();
    assert!(s.contains("nan_golden: the golden has 1 non-finite value(s), the first (NaN) at flat index 5"), "{s}");
    assert!(s.contains("nan_output: the output has 1 non-finite"), "{s}");
    assert!(!s.contains("ok:"), "{s}");
    let e = r.compare_flat("shape", &want, &[4, 6], &Tensor::new(&[2, 12], want.clone()).unwrap()).unwrap_err().to_string();
    assert!(e.contains("[4, 6]") && e.contains("[2, 12]"), "{e}");
    for tol in [0.0, -1e-3, f64::NAN, f64::INFINITY, 1.0, 5.0] {
        let e = sgwam::verify::verify("t5", Path::new("/nonexistent"), Path::new("/nonexistent"), &CpuBackend, Some(tol))
            .unwrap_err()
            .to_string();
        assert!(e.contains("--tol"), "{tol}: {e}");
    }
}

fn tiny_policy(tag: &str) -> (Scratch, Policy) {
    let (s, dir) = tiny_edited(tag, |_| {});
    let p = Policy::load(&dir, Box::new(CpuBackend)).unwrap();
    (s, p)
}

fn observation(p: &Policy) -> Observation {
    let images = p.bundle.cameras().iter().enumerate().map(|(i, c)| (c.clone(), random_image(64, 96, i as u64))).collect();
    let mut rng = Rng::new(4);
    Observation { images, state: rng.normal_vec(p.bundle.dims.state_dim, 0.5), instruction: "put the red block in the bowl".into() }
}

/// Requests that would make nonsense actions are errors before any model work: an absurd
/// guidance scale, a step count past the limit, a state far outside the statistics, a long
/// instruction; the policy stays usable, and its actions pass the action guard.
#[test]
fn policy_refuses_nonsense_requests() {
    let (_s, mut p) = tiny_policy("hard_policy");
    let obs = observation(&p);
    let o = InferOptions { num_steps: Some(2), ..Default::default() };
    let chunk = p.infer(&obs, &o).unwrap();
    assert!(chunk.actions.iter().all(|x| x.is_finite()));
    let peak = activation_peak_bytes(p.planner_graphs()[0]);
    assert!(peak > 0, "planner activation peak");
    for (opts, want) in [
        (InferOptions { guidance_scale: Some(1e27), ..o.clone() }, "SGWAM_MAX_GUIDANCE_SCALE"),
        (InferOptions { guidance_scale: Some(-2.0), ..o.clone() }, "guidance scale -2"),
        (InferOptions { num_steps: Some(1 << 40), ..o.clone() }, "SGWAM_MAX_STEPS"),
    ] {
        let t = Instant::now();
        let e = p.infer(&obs, &opts).unwrap_err().to_string();
        assert!(e.contains(want), "{e}");
        assert!(t.elapsed() < Duration::from_secs(2), "refused only after {:?}", t.elapsed());
    }
    let mut far = observation(&p);
    far.state[3] = 1e6;
    let e = p.infer(&far, &o).unwrap_err().to_string();
    assert!(e.contains("state[3] = 1000000") && e.contains("outside the bundle's statistics"), "{e}");
    let mut long = observation(&p);
    long.instruction = "pick up the block ".repeat(2000);
    let e = p.infer(&long, &o).unwrap_err().to_string();
    assert!(e.contains("instruction"), "{e}");
    assert!(p.infer(&obs, &o).is_ok(), "the policy stays usable");
    // the action guard itself
    let e = check_actions(&[0.1, f32::NAN], 2, 1.0).unwrap_err().to_string();
    assert!(e.contains("non-finite action [0, 1]"), "{e}");
    let e = check_actions(&[0.1, 3e26], 2, 15.0).unwrap_err().to_string();
    assert!(e.contains("guidance scale 15"), "{e}");
    assert!(check_actions(&[0.5, -0.9], 2, 1.0).is_ok());
}

/// `sgwam run` checks its output paths before loading anything, and `--out x.npy` would have
/// overwritten its own JSON.
#[test]
fn run_output_paths_are_checked_first() {
    let s = Scratch::new("hard_out");
    let run = |args: &[&str]| {
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_sgwam")).args(args).output().unwrap();
        (o.status.success(), String::from_utf8_lossy(&o.stderr).to_string())
    };
    let missing = s.path().join("no_bundle");
    let npy = s.path().join("x.npy");
    let (ok, e) = run(&["run", "--backend", "cpu", "--bundle", p(&missing), "--out", p(&npy)]);
    assert!(!ok && e.contains("x.json") && !e.contains("no_bundle"), "{e}");
    let under_file = s.path().join("file");
    std::fs::write(&under_file, "x").unwrap();
    let (ok, e) = run(&["run", "--backend", "cpu", "--bundle", p(&missing), "--out", p(&under_file.join("a.json"))]);
    assert!(!ok && e.contains("is not a directory") && !e.contains("no_bundle"), "{e}");
}
