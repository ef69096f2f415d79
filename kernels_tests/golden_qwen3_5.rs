//! Qwen3.5 trunk against the committed transformers goldens (cpu ≤ 1e-4, wgpu ≤ 1e-3),
//! and malformed checkpoints (missing tensor, wrong shape, truncated file) whose
//! errors must name the tensor or the file.

use std::path::{Path, PathBuf};

use sgwam::backend::cpu::CpuBackend;
use sgwam::backend::Backend;

const CASES: &[&str] = &["tiny_f32", "tiny_bf16_two_images", "tiny_vheads"];

fn case_dir(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("kernels_tests/golden/qwen3_5").join(name)
}

fn check(be: &dyn Backend, tol: f64) {
    for case in CASES {
        let dir = case_dir(case);
        let r = sgwam::verify::qwen3_5::verify(&dir, &dir.join("golden.safetensors"), be, tol)
            .unwrap_or_else(|e| panic!("{case} on {}: {e}", be.name()));
        r.print();
        assert_eq!(r.rows.len(), 2, "{case}: both last_hidden_state and image_embeds compared");
        assert!(r.passed(), "{case} on {}: max rel error {:.3e} > {tol:.0e}", be.name(), r.max_rel());
    }
}

#[test]
fn qwen3_5_goldens_cpu() {
    check(&CpuBackend, 1e-4);
}

#[test]
fn qwen3_5_goldens_wgpu() {
    check(crate::harness::gpu(), 1e-3);
}

/// A scratch copy of `tiny_f32` whose model.safetensors is rewritten by `edit`.
fn scratch(tag: &str, edit: impl FnOnce(&[u8]) -> Vec<u8>) -> PathBuf {
    let src = case_dir("tiny_f32");
    let dir = std::env::temp_dir().join(format!("sgwam_qwen3_5_{tag}_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::copy(src.join("config.json"), dir.join("config.json")).unwrap();
    let bytes = std::fs::read(src.join("model.safetensors")).unwrap();
    std::fs::write(dir.join("model.safetensors"), edit(&bytes)).unwrap();
    dir
}

/// Re-serializes a safetensors file with tensors dropped or reshaped.
fn rewrite(bytes: &[u8], drop: &str, reshape: Option<(&str, Vec<usize>)>) -> Vec<u8> {
    let st = safetensors::SafeTensors::deserialize(bytes).unwrap();
    let mut views = vec![];
    for (name, v) in st.tensors() {
        if name == drop {
            continue;
        }
        let shape = match &reshape {
            Some((n, s)) if *n == name => s.clone(),
            _ => v.shape().to_vec(),
        };
        views.push((name.to_string(), safetensors::tensor::TensorView::new(v.dtype(), shape, v.data()).unwrap()));
    }
    safetensors::serialize(views, None).unwrap()
}

fn verify_err(dir: &Path) -> String {
    let golden = case_dir("tiny_f32").join("golden.safetensors");
    match sgwam::verify::qwen3_5::verify(dir, &golden, &CpuBackend, 1e-4) {
        Ok(r) => panic!("malformed checkpoint {} verified: {:?}", dir.display(), r.rows),
        Err(e) => e.to_string(),
    }
}

#[test]
fn qwen3_5_malformed_checkpoints() {
    // A missing decoder tensor.
    let t = "model.language_model.layers.3.self_attn.k_norm.weight";
    let dir = scratch("missing", |b| rewrite(b, t, None));
    let e = verify_err(&dir);
    assert!(e.contains(t) && e.contains("missing"), "{e}");
    // A missing vision tensor (the Conv3d patch kernel).
    let t = "model.visual.patch_embed.proj.weight";
    let dir2 = scratch("missing_conv", |b| rewrite(b, t, None));
    let e = verify_err(&dir2);
    assert!(e.contains(t), "{e}");
    // A wrong shape: up_proj stored transposed ([32, 48] instead of [48, 32]).
    let t = "model.language_model.layers.1.mlp.up_proj.weight";
    let dir3 = scratch("shape", |b| rewrite(b, "", Some((t, vec![32, 48]))));
    let e = verify_err(&dir3);
    assert!(e.contains(t) && e.contains("[32, 48]") && e.contains("[48, 32]"), "{e}");
    // A truncated file.
    let dir4 = scratch("truncated", |b| b[..b.len() / 2].to_vec());
    let e = verify_err(&dir4);
    assert!(e.contains("model.safetensors"), "{e}");
    // A config field missing.
    let dir5 = scratch("config", |b| b.to_vec());
    let cfg = std::fs::read_to_string(dir5.join("config.json")).unwrap().replace("\"linear_conv_kernel_dim\"", "\"renamed_kernel_dim\"");
    std::fs::write(dir5.join("config.json"), cfg).unwrap();
    let e = verify_err(&dir5);
    assert!(e.contains("text_config.linear_conv_kernel_dim"), "{e}");
    for d in [dir, dir2, dir3, dir4, dir5] {
        let _ = std::fs::remove_dir_all(d);
    }
}
