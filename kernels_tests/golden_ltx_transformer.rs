//! LTX-Video DiT against the diffusers 0.43 goldens (scalar and per-token timesteps,
//! scaled / raw / explicit rope coordinates), on the CPU reference and on wgpu.

use std::path::Path;

use sgwam::backend::cpu::CpuBackend;
use sgwam::backend::Backend;
use sgwam::verify;

const DIR: &str = "kernels_tests/golden/ltx_transformer/tiny";

fn check(be: &dyn Backend, tol: f64) {
    let r = verify::verify("ltx_transformer", Path::new(DIR), Path::new(DIR), be, Some(tol)).unwrap();
    r.print();
    // Four cases, each with a sample row; the main case adds e, temb and both rope tables.
    assert_eq!(r.rows.len(), 4 + 4, "rows: {:?}", r.rows.iter().map(|r| &r.output).collect::<Vec<_>>());
    assert!(r.passed(), "ltx_transformer on {}: max rel {:.3e} > {tol:.0e}", be.name(), r.max_rel());
}

#[test]
fn ltx_transformer_goldens_cpu() {
    check(&CpuBackend, 1e-4);
}

#[test]
fn ltx_transformer_goldens_wgpu() {
    check(crate::harness::gpu(), 1e-3);
}

#[test]
fn ltx_transformer_goldens_wgpu_gpu_tiling() {
    check(&crate::harness::gpu_tiling(), 1e-3);
}

#[test]
fn ltx_transformer_bad_inputs_are_errors() {
    use sgwam::model::ltx::{self, LtxSpec, VideoCoords, VideoGrid};
    use sgwam::tensor::Tensor;
    let (cfg, w) = ltx::load_checkpoint(Path::new(DIR)).unwrap();
    let spec = LtxSpec {
        batch: 1,
        grid: VideoGrid::new(2, 3, 5),
        coords: VideoCoords::Raw,
        per_token_timestep: false,
        text_len: 8,
        text_batch: 1,
        debug_outputs: false,
    };
    let g = ltx::build_ltx_graph(&cfg, &w, &spec).unwrap();
    // A timestep count that fits neither [B] nor [B, N].
    let hs = Tensor::zeros(&[1, 30, 8]);
    let text = Tensor::zeros(&[1, 8, 32]);
    assert!(ltx::ltx_inputs(&spec, hs.clone(), &[1.0, 2.0], text.clone(), &[1.0; 8]).is_err());
    // Wrong latent channels: the run names the input.
    let mut ins = ltx::ltx_inputs(&spec, hs, &[700.0], text, &[1.0; 8]).unwrap();
    ins.insert("hidden_states".into(), Tensor::zeros(&[1, 30, 7]));
    let e = CpuBackend.compile(&g, &w).unwrap().run(&ins).expect_err("bad shape must fail").to_string();
    assert!(e.contains("hidden_states"), "{e}");
    // A checkpoint whose weight has the wrong shape fails while building, naming the tensor.
    let mut bad = sgwam::weights::WeightStore::new();
    for (n, t) in w.iter() {
        if n == "proj_out.weight" {
            bad.insert_f32(n, &[8, 31], vec![0.5; 8 * 31]);
        } else {
            bad.insert_bytes(n, t.dtype, &t.shape, t.bytes().unwrap().to_vec());
        }
    }
    let e = ltx::build_ltx_graph(&cfg, &bad, &spec).expect_err("bad weight must fail").to_string();
    assert!(e.contains("proj_out.weight"), "{e}");
    // A config with an unsupported field.
    let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(format!("{DIR}/config.json")).unwrap()).unwrap();
    v["patch_size"] = 2.into();
    let e = ltx::LtxConfig::from_json(&v, "cfg").err().unwrap().to_string();
    assert!(e.contains("patch_size"), "{e}");
    // Packing [B, C, F, H, W] → [B, F·H·W, C] in (f, h, w) order; a wrong rank is an error.
    let lat = Tensor::new(&[1, 2, 1, 2, 3], (0..12).map(|x| x as f32).collect()).unwrap();
    let p = ltx::pack_latents(&lat).unwrap();
    assert_eq!(p.shape, [1, 6, 2]);
    assert_eq!(&p.f32().unwrap()[..4], &[0.0, 6.0, 1.0, 7.0]);
    assert!(ltx::pack_latents(&Tensor::zeros(&[2, 3])).is_err());
}
