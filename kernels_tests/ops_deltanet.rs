//! The gated delta rule: the wgpu kernels (chunked WY form on the GPU tiling,
//! per-column recurrence on the CPU/naive tilings) against the CPU reference
//! token-by-token recurrence, at lengths around the chunk size 64, with more
//! value heads than key heads, batches, and value dims that are not a multiple
//! of the kernel's column tile.

use crate::harness::*;
use sgwam::graph::DeltaCfg;
use sgwam::tensor::{DType, Rng};
use sgwam::weights::WeightStore;

/// Checks the case on every variant and returns it (its graph and weights), for the tests that
/// also count its dispatches.
fn gdr_case(bn: usize, l: usize, cfg: DeltaCfg) -> Case {
    let name = format!("gated_delta_rule b{bn} l{l} nk{} nv{} dk{} dv{}", cfg.n_k_heads, cfg.n_v_heads, cfg.k_dim, cfg.v_dim);
    let nv = cfg.n_v_heads;
    let mut ws = WeightStore::new();
    let mut rng = Rng::new(hash(&name));
    // A_log spans the checkpoint's range (A = e^A_log ∈ [0.01, 16] upstream); dt_bias ~ N(0, 1).
    let a_log: Vec<f32> = (0..nv).map(|_| (0.01f32 + rng.uniform() * 16.0).ln()).collect();
    ws.insert_f32("A_log", &[nv], a_log);
    rand_weight(&mut ws, &mut rng, "dt_bias", &[nv], DType::F32, 1.0);
    let case = Case::build(&name, TOL_F32, ws, |b, ins, rng| {
        let qkv = rand_input(b, ins, rng, "qkv", &[bn, l, cfg.channels()], 1.0);
        let a = rand_input(b, ins, rng, "a", &[bn, l, nv], 1.5);
        let bb = rand_input(b, ins, rng, "b", &[bn, l, nv], 1.5);
        let al = b.weight("A_log", &[nv]).unwrap();
        let dt = b.weight("dt_bias", &[nv]).unwrap();
        let y = b.gated_delta_rule(qkv, a, bb, al, dt, cfg).unwrap();
        b.output("y", y);
    });
    eprintln!("{name}: {:?}", case.check());
    case
}

#[test]
fn gated_delta_rule_chunk_boundaries() {
    let cfg = DeltaCfg { n_k_heads: 2, n_v_heads: 2, k_dim: 16, v_dim: 16 };
    for l in [1, 63, 64, 65, 130] {
        gdr_case(1, l, cfg);
    }
}

#[test]
fn gated_delta_rule_more_value_heads() {
    for l in [1, 63, 64, 65, 130] {
        gdr_case(1, l, DeltaCfg { n_k_heads: 1, n_v_heads: 4, k_dim: 32, v_dim: 8 });
    }
    gdr_case(2, 65, DeltaCfg { n_k_heads: 2, n_v_heads: 4, k_dim: 16, v_dim: 12 });
}

#[test]
fn gated_delta_rule_wide_heads() {
    // 2B-like head dims (dk = dv = 128), a value dim off the 8-column tile, and
    // dk > 128 (beyond the chunked kernel: every tiling takes the recurrence).
    gdr_case(1, 70, DeltaCfg { n_k_heads: 1, n_v_heads: 1, k_dim: 128, v_dim: 128 });
    gdr_case(2, 33, DeltaCfg { n_k_heads: 1, n_v_heads: 2, k_dim: 64, v_dim: 20 });
    gdr_case(1, 40, DeltaCfg { n_k_heads: 1, n_v_heads: 1, k_dim: 160, v_dim: 8 });
}

/// Past the gallivm loop budget (65535 iterations per invocation, shared by all loops): the
/// recurrence over 300 tokens × dk 128 needs ~77k, so on lavapipe it runs as two dispatches that
/// carry the state (and still matches the reference) instead of ending its loops early.
#[test]
fn gated_delta_rule_long_sequence_fits_the_loop_budget() {
    gdr_case(1, 300, DeltaCfg { n_k_heads: 1, n_v_heads: 1, k_dim: 128, v_dim: 16 });
}

/// The dispatches `case` compiles to on `g`.
fn dispatches(g: &sgwam::backend::wgpu::WgpuBackend, case: &Case) -> usize {
    g.compile_exec(&case.graph, &case.weights).unwrap().stats.dispatches
}

/// Far past the loop budget (4000 tokens × dk 128 is ~1M iterations for the recurrence, ~560k
/// for the chunked form): the sequence is split into dispatches that carry the state, on every
/// tiling, and still matches the reference — never refused, never cut short. The value dim 12
/// (not whole subgroups of 8 columns) keeps llvmpipe on gdr_tex4, whose loops run per key dim.
#[test]
fn gated_delta_rule_past_the_loop_budget_splits_into_segments() {
    let cfg = DeltaCfg { n_k_heads: 1, n_v_heads: 2, k_dim: 128, v_dim: 12 };
    let case = gdr_case(1, 4000, cfg);
    // On llvmpipe (the CPU adapter) the split is visible in the dispatch count.
    let g = cpu_adapter();
    assert!(g.gpu.loop_budget().is_some(), "the CPU adapter {} reports no loop budget", g.gpu.adapter.name);
    // 250 tokens per recurrence dispatch fit 65535 iterations at dk 128: 16 segments (after one
    // pack of QKV into a texture where the variant reads q and k from one).
    let pack = usize::from(g.variants.textures);
    assert_eq!(dispatches(g, &case), 16 + pack, "recurrence segments on {} ({})", g.gpu.adapter.name, g.variants.describe());
}

/// gdr_sg8 (llvmpipe with subgroups of 8 or 16 and textures, whole subgroups of value columns)
/// loops only over the tokens, so 10000 tokens run in one dispatch (after the pack of QKV), where
/// gdr_tex4 would need 6 at dk 16, and still match the reference on every variant; its subgroup
/// adds and broadcasts spend none of the loop budget at either lane count (else this would be
/// cut short). (Its own split, past 65471 tokens, is out of reach on llvmpipe: QKV's texture
/// holds at most the adapter's largest 2-D texture in rows, 16384 there, and longer sequences
/// take gdr_seq4.) The value dim 16 is whole subgroups at 8 lanes and at 16.
#[test]
fn gated_delta_rule_subgroup_kernel_runs_long_sequences_in_one_dispatch() {
    let cfg = DeltaCfg { n_k_heads: 1, n_v_heads: 1, k_dim: 16, v_dim: 16 };
    let case = gdr_case(1, 10_000, cfg);
    let g = cpu_adapter();
    let (_, lanes, rows) = cpu_adapter_kernels(&case);
    let kernels = kernel_names(&rows);
    if g.variants.textures && lanes.is_some() {
        assert_eq!(dispatches(g, &case), 1 + 1, "gdr_sg8 and the pack on {} ({})", g.gpu.adapter.name, g.variants.describe());
        assert!(kernels.contains(&"gdr_sg8"), "gdr_sg8 at {lanes:?} lanes: ran {kernels:?}");
    }
}

/// gdr_sg8 at the subgroup size of the CPU adapter (LANES = 8, or 16 with 512-bit vectors), over
/// key dims whose texels fill part of one subgroup's load (dk 4, 20), just past a whole one at 16
/// lanes (68: 17 texels), whole ones (128) and the largest (256: 64 texels, every named state
/// variable), with more value heads than key heads and batches; the value dim 8 is whole
/// subgroups at 8 lanes alone (at 16, gdr_tex4 runs). Each checked against the CPU reference on
/// the CPU adapter, with the entry it ran (the other variants' delta rule has its own cases).
#[test]
fn gated_delta_rule_subgroup_kernel_key_dims() {
    for (bn, l, dk, dv) in [(2, 37, 4, 16), (1, 20, 20, 32), (2, 9, 68, 16), (1, 70, 128, 16), (1, 12, 256, 16), (1, 21, 32, 8)] {
        let case = gdr_case(bn, l, DeltaCfg { n_k_heads: 1, n_v_heads: 2, k_dim: dk, v_dim: dv });
        let (v, lanes, rows) = cpu_adapter_kernels(&case);
        let kernels = kernel_names(&rows);
        let want = match lanes.filter(|_| v.textures) {
            Some(n) if dv % n as usize == 0 => "gdr_sg8",
            Some(_) => "gdr_tex4",
            None => continue,
        };
        assert!(kernels.contains(&want), "{}: {want} at {lanes:?} lanes: ran {kernels:?}", case.name);
    }
}

/// The Gated DeltaNet's four input projections as one linear (`qwen3_5::deltanet`): the causal
/// conv reads qkv's rows in place (`Views::rows`, `CausalConv1dParams`' x offset and stride), the
/// delta rule a's and b's (`GatedDeltaParams`' offsets and strides) and the GLU folded into the
/// norm after it z's (`RmsNormParams`' glu offset, stride and row), cut from one
/// [lead | qkv | z | b | a] projection; `lead` columns before it put the views at an offset, on
/// and off vec4s. Against the CPU reference on every variant; without textures, exactly the
/// dispatches of the same graph on qkv, b and a given apart (the slices run nothing). The large
/// case (20K+ values of qkv) is one whose plain qkv lavapipe copies into the conv's texture: its
/// own variant keeps that copy (`LowerCx::conv1d_reads_views`).
#[test]
fn gated_deltanet_reads_qkv_z_b_and_a_of_one_projection() {
    use sgwam::backend::wgpu::kernels::LowerCx;
    // (batch, len, DeltaCfg, lead)
    let cases = [
        (1, 9, DeltaCfg { n_k_heads: 2, n_v_heads: 4, k_dim: 16, v_dim: 8 }, 0),
        (2, 7, DeltaCfg { n_k_heads: 1, n_v_heads: 2, k_dim: 32, v_dim: 16 }, 3),
        (1, 70, DeltaCfg { n_k_heads: 2, n_v_heads: 2, k_dim: 64, v_dim: 32 }, 8),
    ];
    for (bn, l, cfg, lead) in cases {
        let name = format!(
            "gated deltanet of one projection b{bn} l{l} nk{} nv{} dk{} dv{} lead{lead}",
            cfg.n_k_heads, cfg.n_v_heads, cfg.k_dim, cfg.v_dim
        );
        let (c, nv) = (cfg.channels(), cfg.n_v_heads);
        let mut ws = WeightStore::new();
        let mut rng = Rng::new(hash(&name) ^ 43);
        let a_log: Vec<f32> = (0..nv).map(|_| (0.01f32 + rng.uniform() * 16.0).ln()).collect();
        ws.insert_f32("A_log", &[nv], a_log);
        rand_weight(&mut ws, &mut rng, "dt_bias", &[nv], DType::F32, 1.0);
        rand_weight(&mut ws, &mut rng, "conv1d.weight", &[c, 1, 4], DType::F32, 0.5);
        rand_weight(&mut ws, &mut rng, "norm.weight", &[cfg.v_dim], DType::F32, 0.5);
        let zw = nv * cfg.v_dim;
        let build = |joined: bool| {
            Case::build(&name, TOL_F32, ws.clone(), |b, ins, rng| {
                let (qkv, z, bb, a) = if joined {
                    let x = rand_input(b, ins, rng, "proj", &[bn, l, lead + c + zw + 2 * nv], 1.0);
                    let z = b.slice(x, 2, lead + c, zw).unwrap();
                    let bb = b.slice(x, 2, lead + c + zw, nv).unwrap();
                    (b.slice(x, 2, lead, c).unwrap(), z, bb, b.slice(x, 2, lead + c + zw + nv, nv).unwrap())
                } else {
                    let qkv = rand_input(b, ins, rng, "qkv", &[bn, l, c], 1.0);
                    let z = rand_input(b, ins, rng, "z", &[bn, l, zw], 1.0);
                    (qkv, z, rand_input(b, ins, rng, "b", &[bn, l, nv], 1.5), rand_input(b, ins, rng, "a", &[bn, l, nv], 1.5))
                };
                let w = b.weight("conv1d.weight", &[c, 1, 4]).unwrap();
                let u = b.causal_conv1d(qkv, w, true).unwrap();
                let al = b.weight("A_log", &[nv]).unwrap();
                let dt = b.weight("dt_bias", &[nv]).unwrap();
                let o = b.gated_delta_rule(u, a, bb, al, dt, cfg).unwrap();
                let nw = b.weight("norm.weight", &[cfg.v_dim]).unwrap();
                let o = b.rms_norm(o, Some(nw), cfg.v_dim, 1e-6, false).unwrap();
                let y = b.glu(z, o, sgwam::graph::Unary::Silu).unwrap();
                b.output("y", y);
            })
        };
        let (joined, apart) = (build(true), build(false));
        eprintln!("{name}: {:?}", joined.check());
        for v in variants() {
            let be = gpu().with_variants(v);
            let n = |c: &Case| be.compile_exec(&c.graph, &c.weights).unwrap().stats.dispatches;
            // A qkv slice copied where the variant's conv would copy a plain qkv into its texture
            // (then the copy and the texture's fill).
            let copied = !LowerCx::conv1d_reads_views(v, c, bn * l * c) as usize;
            assert_eq!(n(&joined), n(&apart) + copied, "{name} [{}]: the slices of the projection run nothing", v.describe());
        }
        cpu_adapter_kernels(&joined);
    }
}
