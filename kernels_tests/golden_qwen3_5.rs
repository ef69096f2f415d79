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
    // Every kernel variant: the GPU tiling runs the chunked delta rule, the CPU one the recurrence.
    for v in crate::harness::variants() {
        check(&crate::harness::gpu().with_variants(v), 1e-3);
    }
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
        Err(e) => {
            eprintln!("{}: {e}", dir.display());
            e.to_string()
        }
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

/// The planner's composition: B = 2 views of the same prompt (ids [2, L], both images
/// through one vision-tower call, spliced batched), plus 5 extra embedding rows
/// appended after the prompt (query tokens) on positions that continue the text.
/// Each view's prompt rows must match the golden (causality keeps the extra rows
/// from reaching them), on cpu and on every wgpu variant.
#[test]
fn qwen3_5_batched_views_with_appended_rows() {
    use sgwam::golden::Golden;
    use sgwam::graph::GraphBuilder;
    use sgwam::model::qwen3_5::*;
    use sgwam::tensor::Tensors;
    use sgwam::tensor::{compare, DType, Rng, Tensor};
    let dir = case_dir("tiny_f32");
    let model = Qwen35::load(&dir).unwrap();
    let cfg = &model.config;
    let g = Golden::open(&dir.join("golden.safetensors")).unwrap();
    let ids = g.ids("input_ids").unwrap().i32().unwrap().to_vec();
    let (_, gr) = g.ints("image_grid_thw").unwrap();
    let grid = [gr[0] as usize, gr[1] as usize, gr[2] as usize];
    let px = g.f32("pixel_values").unwrap();
    let want = g.f32("last_hidden_state").unwrap();
    let (l, h, extra) = (ids.len(), cfg.text.hidden_size, 5);
    let graph = {
        let mut b = GraphBuilder::new(&model.weights);
        let idv = b.input("ids", &[2, l], DType::I32);
        let emb = embed_tokens(&mut b, &cfg.text, idv).unwrap();
        let pxv = b.input("px", &[2 * px.shape[0], px.shape[1]], DType::F32);
        let img = vision_tower(&mut b, &cfg.vision, pxv, &[grid, grid]).unwrap();
        let pad: Vec<bool> = ids.iter().map(|&t| t == cfg.image_token_id).collect();
        let x = splice_images(&mut b, emb, img, &[pad.clone(), pad]).unwrap();
        let q = b.input("queries", &[2, extra, h], DType::F32);
        let x = b.concat(&[x, q], 1).unwrap();
        let types = token_types(&ids, cfg.image_token_id, cfg.video_token_id);
        let mut pos = Positions::from_token_types(&types, &[grid], &[], cfg.vision.spatial_merge_size).unwrap();
        pos.extend_text(extra);
        let y = decoder(&mut b, &cfg.text, x, &pos).unwrap();
        b.output("y", y);
        b.finish()
    };
    let mut ins = Tensors::new();
    ins.insert("ids".into(), Tensor::new_i32(&[2, l], [ids.clone(), ids.clone()].concat()).unwrap());
    let pxs = px.f32().unwrap();
    ins.insert("px".into(), Tensor::new(&[2 * px.shape[0], px.shape[1]], [pxs, pxs].concat()).unwrap());
    let mut rng = Rng::new(5);
    ins.insert("queries".into(), Tensor::new(&[2, extra, h], rng.normal_vec(2 * extra * h, 0.5)).unwrap());
    let mut backends: Vec<(sgwam::backend::wgpu::WgpuBackend, f64)> =
        crate::harness::variants().into_iter().map(|v| (crate::harness::gpu().with_variants(v), 1e-3)).collect();
    let mut runs: Vec<(String, Tensors, f64)> =
        vec![("cpu".into(), CpuBackend.compile(&graph, &model.weights).unwrap().run(&ins).unwrap(), 1e-4)];
    for (be, tol) in backends.drain(..) {
        runs.push((be.name(), be.compile(&graph, &model.weights).unwrap().run(&ins).unwrap(), tol));
    }
    let w = want.f32().unwrap();
    for (name, out, tol) in runs {
        let y = out["y"].f32().unwrap();
        for v in 0..2 {
            let rows = &y[v * (l + extra) * h..][..l * h];
            let s = compare(rows, w);
            assert!(s.max_rel <= tol, "{name}: view {v}: max rel {:.3e} > {tol:.0e}", s.max_rel);
        }
        // The appended rows are computed (finite, not a copy of the input).
        let tail = &y[l * h..(l + extra) * h];
        assert!(tail.iter().all(|x| x.is_finite()) && tail.iter().any(|&x| x.abs() > 1e-3), "{name}: query rows");
        eprintln!("{name}: batched views + appended rows ok");
    }
}

/// Splicing with different pad layouts per batch row (the per-row path).
#[test]
fn qwen3_5_splice_rows_with_different_layouts() {
    use sgwam::graph::GraphBuilder;
    use sgwam::model::qwen3_5::splice_images;
    use sgwam::tensor::Tensors;
    use sgwam::tensor::{DType, Tensor};
    use sgwam::weights::WeightStore;
    let ws = WeightStore::new();
    let (l, h) = (5, 3);
    let masks = vec![vec![false, true, false, false, true], vec![true, true, false, false, false]];
    let graph = {
        let mut b = GraphBuilder::new(&ws);
        let e = b.input("e", &[2, l, h], DType::F32);
        let i = b.input("i", &[4, h], DType::F32);
        let y = splice_images(&mut b, e, i, &masks).unwrap();
        b.output("y", y);
        b.finish()
    };
    let e: Vec<f32> = (0..2 * l * h).map(|x| x as f32).collect();
    let img: Vec<f32> = (0..4 * h).map(|x| 1000.0 + x as f32).collect();
    let mut ins = Tensors::new();
    ins.insert("e".into(), Tensor::new(&[2, l, h], e.clone()).unwrap());
    ins.insert("i".into(), Tensor::new(&[4, h], img.clone()).unwrap());
    let mut want = e.clone();
    let mut k = 0;
    for (bi, m) in masks.iter().enumerate() {
        for (t, &pad) in m.iter().enumerate() {
            if pad {
                want[(bi * l + t) * h..][..h].copy_from_slice(&img[k * h..][..h]);
                k += 1;
            }
        }
    }
    for out in [
        CpuBackend.compile(&graph, &ws).unwrap().run(&ins).unwrap(),
        crate::harness::gpu().compile(&graph, &ws).unwrap().run(&ins).unwrap(),
    ] {
        assert_eq!(out["y"].f32().unwrap(), &want[..]);
    }
    // A pad count that does not match the image rows is an error, not a panic.
    let mut b = GraphBuilder::new(&ws);
    let e = b.input("e", &[2, l, h], DType::F32);
    let i = b.input("i", &[3, h], DType::F32);
    let err = splice_images(&mut b, e, i, &masks).err().unwrap().to_string();
    assert!(err.contains("4 image pad tokens"), "{err}");
}
