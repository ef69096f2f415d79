//! LTX-Video VAE against the committed diffusers goldens (docs/golden/ltx_vae.md),
//! on the CPU reference (≤ 1e-4) and the wgpu device (≤ 1e-3); row-band tiling
//! against a forced small binding limit equals the untiled result.

use std::path::{Path, PathBuf};

use crate::harness::{gpu, variants};
use sgwam::backend::cpu::CpuBackend;
use sgwam::backend::Backend;
use sgwam::golden::Golden;
use sgwam::model::ltx_vae::{DecodeOptions, EncodeOptions, LtxVae, LtxVaeConfig};
use sgwam::policy::vae::{VaeDecoder, VaeEncoder};
use sgwam::tensor::Tensors;
use sgwam::tensor::{compare, DType, Rng, Tensor};
use sgwam::verify::ltx_vae::{verify_decoder, verify_encoder};

fn dir(case: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("kernels_tests/golden/ltx_vae").join(case)
}

const ENC: [(&str, &str); 3] = [
    ("tiny_091", "golden_enc_image.safetensors"),
    ("tiny_091", "golden_enc_video.safetensors"),
    ("tiny_095", "golden_enc_video.safetensors"),
];
const DEC: [(&str, &str); 2] = [("tiny_091", "golden_dec.safetensors"), ("tiny_095", "golden_dec.safetensors")];

fn run_goldens(backend: &dyn Backend, tol: f64, cases: &[(&str, &str)], encoder: bool) {
    for (case, file) in cases {
        let d = dir(case);
        let r = if encoder { verify_encoder(&d, &d.join(file), backend, tol) } else { verify_decoder(&d, &d.join(file), backend, tol) }
            .unwrap_or_else(|e| panic!("{case}/{file} on {}: {e}", backend.name()));
        eprintln!("{case}/{file} on {}:", backend.name());
        for row in &r.rows {
            eprintln!("  {:<28} max_rel {:.3e}", row.output, row.stats.max_rel);
        }
        assert!(r.passed(), "{case}/{file} on {}: max rel error {:.3e} > {tol:.0e}", backend.name(), r.max_rel());
    }
}

#[test]
fn ltx_vae_encoder_goldens_cpu() {
    run_goldens(&CpuBackend, 1e-4, &ENC, true);
}

/// Every kernel variant the device supports (the default one is what `sgwam verify` runs).
#[test]
fn ltx_vae_encoder_goldens_wgpu() {
    for v in variants() {
        run_goldens(&gpu().with_variants(v), 1e-3, &ENC, true);
    }
}

#[test]
fn ltx_vae_decoder_goldens_cpu() {
    run_goldens(&CpuBackend, 1e-4, &DEC, false);
}

#[test]
fn ltx_vae_decoder_goldens_wgpu() {
    for v in variants() {
        run_goldens(&gpu().with_variants(v), 1e-3, &DEC, false);
    }
}

/// Decoding with injected noise differs from decoding without (the paths are distinct),
/// and the noise-free path ignores the seed.
#[test]
fn ltx_vae_decoder_noise_paths_differ() {
    let vae = LtxVae::load(&dir("tiny_091")).unwrap();
    let g = Golden::open(&dir("tiny_091").join("golden_dec.safetensors")).unwrap();
    let z = g.f32("latents").unwrap();
    let opts = DecodeOptions { timestep: 0.05, ..Default::default() };
    let mut dec = VaeDecoder::new(&vae, &CpuBackend, [2, 2, 3], &opts).unwrap();
    let plain = dec.run_raw(&z).unwrap();
    // The decode timestep is an input: changing it changes the output, and back restores it.
    dec.set_timestep(0.5);
    assert!(compare(dec.run_raw(&z).unwrap().f32().unwrap(), plain.f32().unwrap()).max_rel > 1e-3);
    dec.set_timestep(0.05);
    assert_eq!(dec.run_raw(&z).unwrap(), plain);
    let mut noisy = VaeDecoder::new(&vae, &CpuBackend, [2, 2, 3], &DecodeOptions { inject_noise: true, seed: 9, ..opts.clone() }).unwrap();
    assert_eq!(noisy.noise_inputs().len(), 4, "two resnets with two draws each");
    let a = noisy.run_raw(&z).unwrap();
    let b = noisy.run_raw(&z).unwrap();
    assert!(compare(a.f32().unwrap(), plain.f32().unwrap()).max_rel > 1e-2);
    assert!(compare(a.f32().unwrap(), b.f32().unwrap()).max_rel > 1e-2, "each call draws fresh noise");
}

fn rand_video(shape: &[usize], seed: u64) -> Tensor {
    let mut rng = Rng::new(seed);
    let n = shape.iter().product();
    Tensor::new(shape, (0..n).map(|_| rng.uniform() * 2.0 - 1.0).collect()).unwrap()
}

fn assert_same(what: &str, a: &Tensor, b: &Tensor, tol: f64) {
    assert_eq!(a.shape, b.shape, "{what}: shapes");
    let s = compare(a.f32().unwrap(), b.f32().unwrap());
    eprintln!("{what}: tiled vs untiled max_rel {:.3e}", s.max_rel);
    assert!(!s.non_finite && s.max_rel <= tol, "{what}: tiled vs untiled max rel {:.3e}", s.max_rel);
}

/// A binding limit of a third of the largest activation forces row bands; the banded
/// encoder (halo rows from neighbouring bands) reproduces the untiled one.
#[test]
fn ltx_vae_tiled_encoder_equals_untiled() {
    for case in ["tiny_091", "tiny_095"] {
        let vae = LtxVae::load(&dir(case)).unwrap();
        let frames = [5, 96, 64];
        let full = vae.encoder_graph(frames, u64::MAX).unwrap();
        assert_eq!(full.plan.bands(), 1);
        let limit = full.plan.max_value_bytes / 3;
        let x = rand_video(&[1, 3, 5, 96, 64], 17);
        for be in [&CpuBackend as &dyn Backend, gpu()] {
            let want = VaeEncoder::new(&vae, be, frames, &EncodeOptions::default()).unwrap().run(&x).unwrap();
            let mut enc = VaeEncoder::new(&vae, be, frames, &EncodeOptions { max_binding: Some(limit) }).unwrap();
            assert!(enc.plan.bands() >= 3, "{case}: {:?}", enc.plan);
            assert!(enc.plan.max_value_bytes <= limit);
            let got = enc.run(&x).unwrap();
            assert_same(&format!("{case} encoder {} bands on {}", enc.plan.bands(), be.name()), &got, &want, 1e-6);
        }
    }
}

/// The same for the decoder, with recorded-style noise fed to the injecting resnets
/// (sliced per band).
#[test]
fn ltx_vae_tiled_decoder_equals_untiled() {
    let vae = LtxVae::load(&dir("tiny_091")).unwrap();
    let lat = [2, 5, 3];
    let full = vae.decoder_graph(lat, true, u64::MAX).unwrap();
    let limit = full.plan.max_value_bytes / 4;
    let z = rand_video(&[1, 16, 2, 5, 3], 23);
    let opts = DecodeOptions { timestep: 0.05, inject_noise: true, ..Default::default() };
    for be in [&CpuBackend as &dyn Backend, gpu()] {
        let mut d0 = VaeDecoder::new(&vae, be, lat, &opts).unwrap();
        let mut rng = Rng::new(5);
        let mut noise = Tensors::new();
        for (name, [h, w]) in d0.noise_inputs().to_vec() {
            noise.insert(name, Tensor::new(&[h, w], rng.normal_vec(h * w, 1.0)).unwrap());
        }
        let want = d0.run_raw_with_noise(&z, &noise).unwrap();
        let mut d1 = VaeDecoder::new(&vae, be, lat, &DecodeOptions { max_binding: Some(limit), ..opts.clone() }).unwrap();
        assert!(d1.plan.bands() >= 3, "{:?}", d1.plan);
        let got = d1.run_raw_with_noise(&z, &noise).unwrap();
        assert_same(&format!("decoder {} bands on {}", d1.plan.bands(), be.name()), &got, &want, 1e-6);
    }
}

/// A limit below one latent row of the largest value is a clear error, not a panic.
#[test]
fn ltx_vae_limit_too_small_is_an_error() {
    let vae = LtxVae::load(&dir("tiny_091")).unwrap();
    let e = vae.encoder_graph([1, 64, 64], 1024).err().expect("must not fit").to_string();
    assert!(e.contains("storage binding limit of 1024 bytes"), "{e}");
}

/// Random weights from the config alone (the 0.9.0 layout here, which has no golden:
/// unconditioned decoder, channel-changing up-block conv_in), encode → decode round trip
/// with the CPU and wgpu backends agreeing.
#[test]
fn ltx_vae_random_090_layout_backends_agree() {
    let cfg = LtxVaeConfig {
        block_out_channels: vec![4, 8, 8, 8],
        layers_per_block: vec![1, 1, 1, 1, 1],
        spatio_temporal_scaling: vec![true, true, false, false],
        decoder_block_out_channels: vec![4, 8, 8, 8],
        decoder_layers_per_block: vec![1, 1, 1, 1, 1],
        decoder_spatio_temporal_scaling: vec![true, true, false, false],
        latent_channels: 8,
        ..LtxVaeConfig::default()
    };
    let vae = LtxVae::random(cfg, 3, DType::BF16).unwrap();
    assert!(vae.decoder_layout.blocks.iter().any(|b| b.conv_in));
    let x = rand_video(&[1, 3, 5, 32, 48], 4);
    let zc = sgwam::policy::vae::encode(&vae, &CpuBackend, &x).unwrap();
    let zg = sgwam::policy::vae::encode(&vae, gpu(), &x).unwrap();
    assert_eq!(zc.shape, [1, 8, 2, 2, 3]);
    assert!(compare(zg.f32().unwrap(), zc.f32().unwrap()).max_rel < 1e-3);
    let n = vae.normalize(&zc).unwrap();
    let back = vae.denormalize(&n).unwrap();
    assert!(compare(back.f32().unwrap(), zc.f32().unwrap()).max_rel < 1e-5);
    let vc = sgwam::policy::vae::decode(&vae, &CpuBackend, &n, &DecodeOptions::default()).unwrap();
    let vg = sgwam::policy::vae::decode(&vae, gpu(), &n, &DecodeOptions::default()).unwrap();
    assert_eq!(vc.shape, [1, 3, 5, 32, 48]);
    assert!(compare(vg.f32().unwrap(), vc.f32().unwrap()).max_rel < 1e-3);
}

/// Bad inputs and checkpoints fail naming what is wrong.
#[test]
fn ltx_vae_errors_name_the_problem() {
    let vae = LtxVae::load(&dir("tiny_091")).unwrap();
    let e = VaeEncoder::new(&vae, &CpuBackend, [4, 64, 64], &EncodeOptions::default()).err().unwrap().to_string();
    assert!(e.contains("1 + k·4 frames"), "{e}");
    let e = VaeEncoder::new(&vae, &CpuBackend, [1, 60, 64], &EncodeOptions::default()).err().unwrap().to_string();
    assert!(e.contains("multiples of 16"), "{e}");
    let mut enc = VaeEncoder::new(&vae, &CpuBackend, [1, 64, 64], &EncodeOptions::default()).unwrap();
    let e = enc.run(&Tensor::zeros(&[1, 3, 1, 32, 64])).unwrap_err().to_string();
    assert!(e.contains("compiled for"), "{e}");
    // A checkpoint missing a tensor names it.
    let mut ws = sgwam::weights::WeightStore::new();
    for (name, w) in vae.weights.iter() {
        if name != "encoder.down_blocks.0.conv_out.norm3.bias" {
            ws.insert_bytes(name, w.dtype, &w.shape, w.bytes().unwrap().to_vec());
        }
    }
    let e = LtxVae::from_store(vae.config.clone(), ws).err().unwrap().to_string();
    assert!(e.contains("encoder.down_blocks.0.conv_out.norm3.bias"), "{e}");
}

/// The binding-limit requirement at size: a mid-size random 0.9.1-layout VAE (encoder
/// 32-64-128-128, decoder 128-64-32, real depths, 128 latent channels) encodes one
/// 256×256 frame and decodes 2 latent frames into 9 frames of 256×256 on the device,
/// under its own binding limit and under a forced limit of a quarter of the largest
/// untiled activation (tiled == untiled).
/// Slow on lavapipe: `cargo test --test kernels ltx_vae_mid -- --ignored --nocapture`.
#[test]
#[ignore]
fn ltx_vae_mid_256_within_binding_limit() {
    let vae = LtxVae::random(LtxVaeConfig::mid_091(), 1, DType::BF16).unwrap();
    let be = gpu();
    let x = rand_video(&[1, 3, 1, 256, 256], 31);
    let t = std::time::Instant::now();
    let mut e0 = VaeEncoder::new(&vae, be, [1, 256, 256], &EncodeOptions::default()).unwrap();
    let want = e0.run(&x).unwrap();
    eprintln!("mid encode 256×256: {:?} in {:.2?} (with compile)", e0.plan, t.elapsed());
    let lim = e0.plan.max_value_bytes / 4;
    let mut e1 = VaeEncoder::new(&vae, be, [1, 256, 256], &EncodeOptions { max_binding: Some(lim) }).unwrap();
    assert!(e1.plan.bands() >= 2 && e1.plan.max_value_bytes <= lim, "{:?}", e1.plan);
    assert_same(&format!("mid encoder, {} bands under {lim} B", e1.plan.bands()), &e1.run(&x).unwrap(), &want, 1e-6);
    let z = rand_video(&[1, 128, 2, 8, 8], 32);
    let opts = DecodeOptions { timestep: 0.05, ..Default::default() };
    let t = std::time::Instant::now();
    let mut d0 = VaeDecoder::new(&vae, be, [2, 8, 8], &opts).unwrap();
    let want = d0.run_raw(&z).unwrap();
    eprintln!("mid decode 2×8×8: {:?} in {:.2?} (with compile)", d0.plan, t.elapsed());
    assert_eq!(want.shape, [1, 3, 9, 256, 256]);
    let lim = d0.plan.max_value_bytes / 4;
    let mut d1 = VaeDecoder::new(&vae, be, [2, 8, 8], &DecodeOptions { max_binding: Some(lim), ..opts }).unwrap();
    assert!(d1.plan.bands() >= 2 && d1.plan.max_value_bytes <= lim, "{:?}", d1.plan);
    assert_same(&format!("mid decoder, {} bands under {lim} B", d1.plan.bands()), &d1.run_raw(&z).unwrap(), &want, 1e-6);
}
