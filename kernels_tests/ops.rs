//! The op table: every kernel family × shapes (odd sizes, length 1,
//! non-multiples of every tile), each with its tolerance.

use crate::harness::*;
use sgwam::backend::wgpu::Variants;
use sgwam::graph::*;
use sgwam::tensor::{DType, Rng, Tensor, Tensors};
use sgwam::weights::WeightStore;

fn run(case: Case) {
    let r = case.check();
    eprintln!("{}: {:?}", case.name, r);
}

/// Checks `case` on every variant, and on the CPU adapter that it runs the subgroup-per-row
/// kernel `entry` (shaders/norm_sg.wgsl) where `sg(variants)` and the adapter has subgroups of 8
/// or 16, and not otherwise.
fn run_norm(case: Case, entry: &str, sg: impl Fn(&Variants) -> bool) {
    let r = case.check();
    eprintln!("{}: {:?}", case.name, r);
    let (v, lanes, rows) = cpu_adapter_kernels(&case);
    let kernels = kernel_names(&rows);
    let want = sg(&v) && lanes.is_some();
    assert_eq!(kernels.contains(&entry), want, "{}: {entry} on the CPU adapter (lanes {lanes:?}): ran {kernels:?}", case.name);
}

#[test]
fn linear_all_dtypes_and_shapes() {
    let shapes = [(1, 1, 1), (1, 64, 1), (3, 17, 5), (4, 32, 4), (37, 64, 130), (65, 96, 67), (130, 33, 200), (7, 300, 9)];
    for &(m, k, n) in &shapes {
        for dt in [DType::F32, DType::F16, DType::BF16] {
            for (bias, res) in [(false, false), (true, false), (true, true), (false, true)] {
                let name = format!("linear m{m} k{k} n{n} {} bias{bias} res{res}", dt.name());
                let mut ws = WeightStore::new();
                let mut rng = Rng::new(hash(&name) ^ 7);
                rand_weight(&mut ws, &mut rng, "l.weight", &[n, k], dt, 1.0 / (k as f32).sqrt());
                rand_weight(&mut ws, &mut rng, "l.bias", &[n], DType::F32, 0.5);
                let tol = if dt == DType::F32 { TOL_F32 } else { TOL_16 };
                run(Case::build(&name, tol, ws, |b, ins, rng| {
                    let x = rand_input(b, ins, rng, "x", &[m, k], 1.0);
                    let r = if res { Some(rand_input(b, ins, rng, "r", &[m, n], 1.0)) } else { None };
                    let y = b.linear_res(x, "l", n, bias, r).unwrap();
                    b.output("y", y);
                }));
            }
        }
    }
}

#[test]
fn linear_batched_3d_input() {
    let mut ws = WeightStore::new();
    let mut rng = Rng::new(3);
    rand_weight(&mut ws, &mut rng, "l.weight", &[48, 40], DType::BF16, 0.2);
    run(Case::build("linear [2,9,40]x[48,40]", TOL_16, ws, |b, ins, rng| {
        let x = rand_input(b, ins, rng, "x", &[2, 9, 40], 1.0);
        let y = b.linear(x, "l", 48, false).unwrap();
        b.output("y", y);
    }));
}

/// `linear_rows`: the DiT's and the action expert's to_q, to_k and to_v (with biases) as one
/// linear on their weights' rows stacked at load (`WeightStore::rows_of`), the [q | k | v]
/// output sliced. The same values as the three linears (CPU reference: bit for bit; every
/// variant against it), in one linear dispatch instead of three; the q and k norms and the
/// attention read the slices in place where the variant does (`Views`), so no dispatch is
/// added. Parts whose weights or biases differ in dtype fall back to the separate linears and a
/// concat.
#[test]
fn linear_rows_is_one_linear_over_stacked_weights() {
    use sgwam::backend::cpu::CpuBackend;
    use sgwam::backend::Backend;
    // (rows, k, d, to_v's weight dtype, to_v's bias dtype)
    let cases = [
        (9, 64, 32, DType::BF16, DType::F32),
        (37, 96, 64, DType::BF16, DType::F32),
        (5, 40, 16, DType::F16, DType::F32),
        (5, 40, 16, DType::BF16, DType::BF16),
    ];
    for (m, k, d, dt_v, dt_vb) in cases {
        let joined = dt_v == DType::BF16 && dt_vb == DType::F32;
        let name = format!("linear_rows m{m} k{k} d{d} to_v {} bias {}", dt_v.name(), dt_vb.name());
        let mut ws = WeightStore::new();
        let mut rng = Rng::new(hash(&name));
        for (p, dt, dtb) in [("a.to_q", DType::BF16, DType::F32), ("a.to_k", DType::BF16, DType::F32), ("a.to_v", dt_v, dt_vb)] {
            rand_weight(&mut ws, &mut rng, &format!("{p}.weight"), &[d, k], dt, 1.0 / (k as f32).sqrt());
            rand_weight(&mut ws, &mut rng, &format!("{p}.bias"), &[d], dtb, 0.5);
        }
        let build = |rows: bool, ws: WeightStore| {
            Case::build(&name, TOL_16, ws, |b, ins, rng| {
                let x = rand_input(b, ins, rng, "x", &[1, m, k], 1.0);
                let (q, kk, v) = if rows {
                    let qkv = b.linear_rows(x, &["a.to_q", "a.to_k", "a.to_v"], &[d, d, d], true).unwrap();
                    (b.slice(qkv, 2, 0, d).unwrap(), b.slice(qkv, 2, d, d).unwrap(), b.slice(qkv, 2, 2 * d, d).unwrap())
                } else {
                    let l = |b: &mut GraphBuilder, p: &str| b.linear(x, p, d, true).unwrap();
                    (l(b, "a.to_q"), l(b, "a.to_k"), l(b, "a.to_v"))
                };
                let (q, kk) = (b.rms_norm(q, None, d, 1e-5, false).unwrap(), b.rms_norm(kk, None, d, 1e-5, false).unwrap());
                let cfg = AttnCfg {
                    n_heads: 2,
                    n_kv_heads: 2,
                    head_dim: d / 2,
                    scale: 0.3,
                    causal: false,
                    mask: MaskKind::None,
                    two_segments: false,
                };
                let y = b.attention(q, kk, v, None, None, cfg).unwrap();
                b.output("y", y);
            })
        };
        let (rows, separate) = (build(true, ws.clone()), build(false, ws));
        let linears = |c: &Case| c.graph.nodes.iter().filter(|n| n.op.kind() == "linear").count();
        assert_eq!(linears(&rows), if joined { 1 } else { 3 }, "{name}: one linear where the parts stack");
        let run_cpu = |c: &Case| CpuBackend.compile(&c.graph, &c.weights).and_then(|mut e| e.run(&c.inputs)).unwrap();
        let (a, b) = (run_cpu(&rows), run_cpu(&separate));
        assert_eq!(a["y"].f32().unwrap(), b["y"].f32().unwrap(), "{name}: the CPU reference, bit for bit");
        rows.check();
        let lanes = gpu().gpu.adapter.broadcast_lanes();
        for v in variants().into_iter().filter(|_| joined) {
            let be = gpu().with_variants(v);
            let n = |c: &Case| be.compile_exec(&c.graph, &c.weights).unwrap().stats.dispatches;
            let norm_copies = (!sgwam::backend::wgpu::kernels::LowerCx::norm_reads_views(v, d, m * d)) as usize * 2;
            let kv_copy =
                (!sgwam::backend::wgpu::kernels::LowerCx::attention_reads_kv_views(v, lanes, d / 2, Some((2 * d, 3 * d)))) as usize;
            assert_eq!(n(&rows) + 2, n(&separate) + norm_copies + kv_copy, "{name} [{}]: two linear dispatches fewer", v.describe());
        }
    }
}

#[test]
fn matmul_batched() {
    for &(bt, m, k, n, tb) in &[(1, 1, 1, 1, false), (2, 5, 7, 3, false), (3, 9, 16, 11, true), (1, 65, 33, 70, true)] {
        run(Case::build(&format!("matmul b{bt} m{m} k{k} n{n} tb{tb}"), TOL_F32, WeightStore::new(), |b, ins, rng| {
            let a = rand_input(b, ins, rng, "a", &[bt, m, k], 1.0);
            let bs = if tb { [bt, n, k] } else { [bt, k, n] };
            let c = rand_input(b, ins, rng, "b", &bs, 1.0);
            let y = b.matmul(a, c, tb).unwrap();
            b.output("y", y);
        }));
    }
}

struct AttnCase {
    b: usize,
    lq: usize,
    lk: usize,
    lk2: usize,
    h: usize,
    hk: usize,
    d: usize,
    causal: bool,
    mask: MaskKind,
}

fn attn_case(c: AttnCase) {
    run(attn_graph(c));
}

fn attn_graph(c: AttnCase) -> Case {
    let name = format!("attention b{} lq{} lk{}+{} h{}/{} d{} causal{} mask{:?}", c.b, c.lq, c.lk, c.lk2, c.h, c.hk, c.d, c.causal, c.mask);
    Case::build(&name, TOL_F32, WeightStore::new(), |b, ins, rng| {
        let q = rand_input(b, ins, rng, "q", &[c.b, c.lq, c.h * c.d], 1.0);
        let k = rand_input(b, ins, rng, "k", &[c.b, c.lk, c.hk * c.d], 1.0);
        let v = rand_input(b, ins, rng, "v", &[c.b, c.lk, c.hk * c.d], 1.0);
        let kv2 = if c.lk2 > 0 {
            Some((
                rand_input(b, ins, rng, "k2", &[c.b, c.lk2, c.hk * c.d], 1.0),
                rand_input(b, ins, rng, "v2", &[c.b, c.lk2, c.hk * c.d], 1.0),
            ))
        } else {
            None
        };
        let lt = c.lk + c.lk2;
        let mask = match c.mask {
            MaskKind::None => None,
            MaskKind::Full => {
                let n = c.b * c.lq * lt;
                let data: Vec<f32> = (0..n).map(|_| if rng.uniform() < 0.3 { -10000.0 } else { rng.normal() }).collect();
                ins.insert("m".into(), Tensor::new(&[c.b, c.lq, lt], data).unwrap());
                Some(b.input("m", &[c.b, c.lq, lt], DType::F32))
            }
            MaskKind::Keys => {
                // Key padding: the tail of each batch row masked, always ≥ 1 key visible.
                let mut data = vec![0f32; c.b * lt];
                for bi in 0..c.b {
                    let keep = 1 + rng.below(lt);
                    for j in keep..lt {
                        data[bi * lt + j] = -10000.0;
                    }
                }
                ins.insert("m".into(), Tensor::new(&[c.b, lt], data).unwrap());
                Some(b.input("m", &[c.b, lt], DType::F32))
            }
            MaskKind::HeadBias | MaskKind::HeadBiasKeys => unreachable!("head-bias cases are in ops_attention_bias.rs"),
        };
        let cfg = AttnCfg {
            n_heads: c.h,
            n_kv_heads: c.hk,
            head_dim: c.d,
            scale: 1.0 / (c.d as f32).sqrt(),
            causal: c.causal,
            mask: c.mask,
            two_segments: c.lk2 > 0,
        };
        let y = b.attention(q, k, v, kv2, mask, cfg).unwrap();
        b.output("y", y);
    })
}

/// The CPU adapter's texture attention (`attn_tex_sg8`, shaders/gen/attention_cpu.py) at the
/// adapter's subgroup size, its `LANES`: 8 with llvmpipe's default 256-bit vectors, 16 with
/// `LP_NATIVE_VECTOR_WIDTH=512` (run the attention tests both ways). Query and key counts off
/// the key blocks of 8 and 16 and on them, a single query and key, causal blocks over cached
/// prefixes, both masks, a second segment starting inside a block, GQA, batch 2 and head dims
/// 16 to 256: each must take attn_tex_sg8 (the kernel profile names it; a case that fell back
/// to another kernel would test nothing here) and match the CPU reference.
#[test]
fn attention_cpu_texture_kernel_at_the_adapter_lanes() {
    use sgwam::backend::cpu::CpuBackend;
    use sgwam::backend::wgpu::Tiling;
    use sgwam::backend::{Backend, Executable, KernelProfile};
    // A device of its own: the kernel profile it turns on is the device's.
    let be = open_cpu_adapter();
    let lanes = be.gpu.adapter.broadcast_lanes().unwrap_or_else(|| {
        let s = be.gpu.adapter.subgroup_size;
        panic!("{}: subgroups of {s:?}, not the 8 or 16 attn_tex_sg8 is written for", be.gpu.adapter.name)
    });
    eprintln!("attn_tex_sg8 on {} with LANES = {lanes}", be.gpu.adapter.name);
    let profile = KernelProfile::default();
    assert!(be.profile_kernels(Some(profile.clone())), "{}: no timestamp queries for the kernel profile", be.gpu.adapter.name);
    let v = Variants { tiling: Tiling::Cpu, subgroups: true, f16: true, textures: true, copies: true, flash: true, linear_fusions: true };
    let be = be.with_variants(v);
    let none = MaskKind::None;
    let cases = [
        AttnCase { b: 1, lq: 37, lk: 37, lk2: 0, h: 4, hk: 2, d: 64, causal: true, mask: none },
        AttnCase { b: 2, lq: 1, lk: 1, lk2: 0, h: 2, hk: 1, d: 16, causal: true, mask: none },
        AttnCase { b: 1, lq: 16, lk: 16, lk2: 0, h: 2, hk: 2, d: 128, causal: true, mask: none },
        AttnCase { b: 1, lq: 17, lk: 33, lk2: 0, h: 2, hk: 1, d: 256, causal: false, mask: none },
        AttnCase { b: 1, lq: 70, lk: 91, lk2: 0, h: 2, hk: 1, d: 64, causal: true, mask: none },
        AttnCase { b: 1, lq: 3, lk: 23, lk2: 0, h: 2, hk: 1, d: 64, causal: true, mask: none },
        AttnCase { b: 2, lq: 13, lk: 29, lk2: 0, h: 4, hk: 4, d: 64, causal: false, mask: MaskKind::Keys },
        AttnCase { b: 1, lq: 5, lk: 130, lk2: 0, h: 3, hk: 3, d: 48, causal: false, mask: MaskKind::Full },
        AttnCase { b: 1, lq: 9, lk: 31, lk2: 9, h: 4, hk: 4, d: 16, causal: false, mask: none },
        AttnCase { b: 2, lq: 37, lk: 67, lk2: 37, h: 2, hk: 2, d: 128, causal: false, mask: MaskKind::Keys },
    ];
    for c in cases {
        let case = attn_graph(c);
        let want = CpuBackend.compile(&case.graph, &case.weights).and_then(|mut e| e.run(&case.inputs)).unwrap();
        let mut exec = be.compile_exec(&case.graph, &case.weights).unwrap();
        exec.poison();
        profile.take();
        let got = exec.run(&case.inputs).unwrap();
        // The attention's dispatches: its kernel's and the K/V packs (copy_to_texture).
        let rows = profile.take().into_iter().filter(|r| r.op == "attention");
        let kernels: Vec<_> = rows.filter(|r| r.kernel.starts_with("attn_")).map(|r| (r.kernel, r.dispatches)).collect();
        assert_eq!(kernels, [("attn_tex_sg8".to_string(), 1)], "{}: the attention's kernel at LANES = {lanes}", case.name);
        assert_outputs(&case, &format!("LANES = {lanes}"), &got, &want);
    }
}

#[test]
fn attention_self_causal_gqa_head_dims() {
    for &d in &[32, 64, 80, 128, 256] {
        attn_case(AttnCase { b: 1, lq: 37, lk: 37, lk2: 0, h: 4, hk: 2, d, causal: true, mask: MaskKind::None });
    }
    attn_case(AttnCase { b: 2, lq: 1, lk: 1, lk2: 0, h: 2, hk: 1, d: 32, causal: true, mask: MaskKind::None });
    attn_case(AttnCase { b: 1, lq: 70, lk: 70, lk2: 0, h: 8, hk: 2, d: 64, causal: false, mask: MaskKind::None });
    // The `small` planner's full-attention layers: several query workgroups, batch 2, d 128.
    attn_case(AttnCase { b: 2, lq: 150, lk: 150, lk2: 0, h: 4, hk: 2, d: 128, causal: true, mask: MaskKind::None });
}

/// Long key sequences: on gallivm (lavapipe) a shader's loops end silently after 65535
/// iterations in total, so these push each CPU variant past its budget and check that the
/// lowering switches to one that fits (attn_row → attn_row4 → attn_wg) instead of truncating.
#[test]
fn attention_long_keys_fit_the_loop_budget() {
    attn_case(AttnCase { b: 2, lq: 300, lk: 300, lk2: 0, h: 4, hk: 2, d: 128, causal: true, mask: MaskKind::None });
    attn_case(AttnCase { b: 1, lq: 5, lk: 1100, lk2: 0, h: 2, hk: 1, d: 128, causal: false, mask: MaskKind::Keys });
    attn_case(AttnCase { b: 1, lq: 9, lk: 1200, lk2: 31, h: 2, hk: 2, d: 30, causal: false, mask: MaskKind::None });
}

/// The GPU tiling's flash kernel (`attn_flash`: 64 queries a workgroup, K/V tiles of 32 keys or
/// fewer in workgroup memory): query counts past one and two blocks, key counts that end inside a
/// tile, causal blocks whose key range ends mid-tile, cached prefixes, masks, GQA, two segments.
/// The GPU-tiling variants run these on every adapter, lavapipe included.
#[test]
fn attention_flash_query_blocks() {
    attn_case(AttnCase { b: 2, lq: 130, lk: 130, lk2: 0, h: 4, hk: 2, d: 32, causal: true, mask: MaskKind::None });
    attn_case(AttnCase { b: 1, lq: 64, lk: 200, lk2: 0, h: 2, hk: 2, d: 16, causal: false, mask: MaskKind::Keys });
    // A causal block over a cached prefix of 21 keys: the block's last query sees 21 + 70 keys.
    attn_case(AttnCase { b: 1, lq: 70, lk: 91, lk2: 0, h: 2, hk: 1, d: 64, causal: true, mask: MaskKind::None });
    attn_case(AttnCase { b: 2, lq: 65, lk: 77, lk2: 0, h: 3, hk: 3, d: 128, causal: false, mask: MaskKind::Full });
    attn_case(AttnCase { b: 2, lq: 100, lk: 45, lk2: 30, h: 2, hk: 1, d: 64, causal: false, mask: MaskKind::Keys });
    attn_case(AttnCase { b: 1, lq: 96, lk: 33, lk2: 0, h: 2, hk: 2, d: 80, causal: false, mask: MaskKind::None });
}

/// A GLU act(a) ⊙ attention folded into the attention (`backend/wgpu/epilogue.rs`), as Qwen3.5's
/// gated attention o ⊙ sigmoid(gate): every attention kernel (per query, per query in vec4s,
/// workgroup per query, flash, the CPU adapters' texture kernel) with GQA, causal, two segments
/// and head dims off the vec4s. The fused graph runs as many dispatches as the attention alone;
/// an attention read by another op too keeps its GLU dispatch.
#[test]
fn attention_with_a_fused_glu() {
    // (batch, lq, lk, lk2, heads, kv heads, d, causal)
    for &(bn, lq, lk, lk2, h, hk, d, causal) in
        &[(1, 37, 37, 0, 4, 2, 64, true), (2, 70, 70, 0, 2, 1, 64, true), (1, 9, 20, 9, 2, 2, 30, false), (1, 40, 40, 0, 4, 1, 256, true)]
    {
        let name = format!("attention+glu b{bn} lq{lq} lk{lk}+{lk2} h{h}/{hk} d{d} causal{causal}");
        let build = |glu: bool, shared: bool| {
            Case::build(&name, TOL_F32, WeightStore::new(), |b, ins, rng| {
                let q = rand_input(b, ins, rng, "q", &[bn, lq, h * d], 1.0);
                let k = rand_input(b, ins, rng, "k", &[bn, lk, hk * d], 1.0);
                let v = rand_input(b, ins, rng, "v", &[bn, lk, hk * d], 1.0);
                let gate = rand_input(b, ins, rng, "gate", &[bn, lq, h * d], 2.0);
                let gate = b.unary(gate, Unary::Relu); // a computed a, not an input
                let kv2 = (lk2 > 0).then(|| {
                    (rand_input(b, ins, rng, "k2", &[bn, lk2, hk * d], 1.0), rand_input(b, ins, rng, "v2", &[bn, lk2, hk * d], 1.0))
                });
                let cfg = AttnCfg {
                    n_heads: h,
                    n_kv_heads: hk,
                    head_dim: d,
                    scale: 1.0 / (d as f32).sqrt(),
                    causal,
                    mask: MaskKind::None,
                    two_segments: lk2 > 0,
                };
                let o = b.attention(q, k, v, kv2, None, cfg).unwrap();
                let y = if glu { b.glu(gate, o, Unary::Sigmoid).unwrap() } else { o };
                b.output("y", y);
                b.output("a", gate); // run in every graph, so the counts differ by the GLU alone
                if shared {
                    b.output("o", o);
                }
            })
        };
        check_glu_fold(build);
    }
}

/// Which GPU-tiling attention kernel the cases of this file take: both, so that neither goes
/// untested (the selection in `kernels::attention::gpu_entry`).
#[test]
fn attention_gpu_cases_cover_flash_and_per_query() {
    use sgwam::backend::wgpu::kernels::attention::{gpu_entry, FLASH_MAX_HEAD_DIM, FLASH_MIN_QUERIES, FLASH_WORKGROUP_BYTES};
    let storage = gpu().gpu.adapter.max_workgroup_storage;
    assert!(storage >= FLASH_WORKGROUP_BYTES, "WebGPU guarantees 16 KiB of workgroup memory; this adapter has {storage}");
    // (lq, d) of the cases above: flash from 64 queries with d ≤ 128, per query otherwise.
    let cases = [(37, 64), (37, 256), (1, 32), (70, 64), (150, 128), (300, 128), (130, 32), (64, 16), (96, 80), (13, 64)];
    let names: std::collections::BTreeSet<_> = cases.iter().map(|&(lq, d)| gpu_entry(true, lq, d, storage).name()).collect();
    assert_eq!(names.into_iter().collect::<Vec<_>>(), ["attn_flash", "attn_wg"]);
    assert_eq!(gpu_entry(true, FLASH_MIN_QUERIES - 1, 64, storage).name(), "attn_wg");
    assert_eq!(gpu_entry(true, FLASH_MIN_QUERIES, FLASH_MAX_HEAD_DIM + 4, storage).name(), "attn_wg");
    assert_eq!(gpu_entry(false, 300, 64, storage).name(), "attn_wg");
}

#[test]
fn attention_cross_and_masks() {
    attn_case(AttnCase { b: 2, lq: 13, lk: 29, lk2: 0, h: 4, hk: 4, d: 64, causal: false, mask: MaskKind::Keys });
    attn_case(AttnCase { b: 1, lq: 5, lk: 130, lk2: 0, h: 3, hk: 3, d: 48, causal: false, mask: MaskKind::Full });
    // Causal over a cached prefix: 3 new queries see 20 old keys plus themselves.
    attn_case(AttnCase { b: 1, lq: 3, lk: 23, lk2: 0, h: 2, hk: 1, d: 64, causal: true, mask: MaskKind::None });
}

#[test]
fn attention_two_segments() {
    attn_case(AttnCase { b: 1, lq: 9, lk: 31, lk2: 9, h: 4, hk: 4, d: 16, causal: false, mask: MaskKind::None });
    attn_case(AttnCase { b: 2, lq: 37, lk: 67, lk2: 37, h: 2, hk: 2, d: 64, causal: false, mask: MaskKind::Keys });
}

/// An attention reads q, k and v in place where each is a view of whole rows at one stride
/// (`views.rs`, `Views::rows`): the vision tower's q, k and v cut out of one qkv projection
/// [B, L, 3·D], at a lead offset on or off whole vec4s, 70 queries (`attn_flash` on the GPU
/// tiling); and joint attention with GQA and a key mask, whose second segment's k and v are cut
/// out of one [k | v] projection. Every variant against the CPU reference; no slice runs, except
/// the k/v slices where the attention may pack K/V into textures (`attention_reads_kv_views`:
/// the CPU adapters' `attn_tex_sg8`) and the texture's copy cannot read the view's rows, one
/// copy each (the first case's rows, 768 bytes apart at whole texels, it can).
#[test]
fn attention_reads_sliced_qkv_in_place() {
    use sgwam::backend::wgpu::kernels::LowerCx;
    // (batch, queries, keys of segment 1 (0: q, k, v from one qkv), heads, kv heads, head_dim, lead)
    let cases = [(1, 70, 0, 2, 2, 32, 0), (1, 70, 0, 2, 2, 32, 3), (2, 9, 21, 4, 2, 16, 2)];
    for &(bn, l, l1, h, hk, d, lead) in &cases {
        let name = format!("attention of sliced q k v b{bn} l{l} l1 {l1} h{h} hk{hk} d{d} lead{lead}");
        let (dq, dkv) = (h * d, hk * d);
        let joint = l1 > 0;
        let build = |view: bool| {
            Case::build(&name, TOL_F32, WeightStore::new(), |b, ins, rng| {
                let (q, k, v) = if !view {
                    let q = rand_input(b, ins, rng, "q", &[bn, l, dq], 1.0);
                    (q, rand_input(b, ins, rng, "k", &[bn, l, dkv], 1.0), rand_input(b, ins, rng, "v", &[bn, l, dkv], 1.0))
                } else if !joint {
                    let qkv = rand_input(b, ins, rng, "qkv", &[bn, l, lead + dq + 2 * dkv], 1.0);
                    let q = b.slice(qkv, 2, lead, dq).unwrap();
                    (q, b.slice(qkv, 2, lead + dq, dkv).unwrap(), b.slice(qkv, 2, lead + dq + dkv, dkv).unwrap())
                } else {
                    let qx = rand_input(b, ins, rng, "qx", &[bn, l, dq + 8], 1.0);
                    let kv = rand_input(b, ins, rng, "kv", &[bn, l, lead + 2 * dkv], 1.0);
                    let q = b.slice(qx, 2, 8, dq).unwrap();
                    (q, b.slice(kv, 2, lead, dkv).unwrap(), b.slice(kv, 2, lead + dkv, dkv).unwrap())
                };
                let cfg = AttnCfg {
                    n_heads: h,
                    n_kv_heads: hk,
                    head_dim: d,
                    scale: 1.0 / (d as f32).sqrt(),
                    causal: false,
                    mask: if joint { MaskKind::Keys } else { MaskKind::None },
                    two_segments: joint,
                };
                let y = if joint {
                    // Segment 1 (the cached video K/V) plain; the action tokens' k and v second.
                    let k1 = rand_input(b, ins, rng, "k1", &[bn, l1, dkv], 1.0);
                    let v1 = rand_input(b, ins, rng, "v1", &[bn, l1, dkv], 1.0);
                    let keep: Vec<f32> = (0..bn * (l1 + l)).map(|j| if j % 5 == 3 { 0.0 } else { 1.0 }).collect();
                    ins.insert("mask".into(), Tensor::new(&[bn, l1 + l], keep.iter().map(|&m| (1.0 - m) * -10000.0).collect()).unwrap());
                    let mask = b.input("mask", &[bn, l1 + l], DType::F32);
                    b.attention(q, k1, v1, Some((k, v)), Some(mask), cfg).unwrap()
                } else {
                    b.attention(q, k, v, None, None, cfg).unwrap()
                };
                b.output("y", y);
            })
        };
        let (view, plain) = (build(true), build(false));
        view.check();
        let lanes = gpu().gpu.adapter.broadcast_lanes();
        for v in variants() {
            let be = gpu().with_variants(v);
            let n = |c: &Case| be.compile_exec(&c.graph, &c.weights).unwrap().stats.dispatches;
            // k's and v's rows (element offset, stride) in their root.
            let rows = if joint {
                [(lead, lead + 2 * dkv), (lead + dkv, lead + 2 * dkv)]
            } else {
                [(lead + dq, lead + dq + 2 * dkv), (lead + dq + dkv, lead + dq + 2 * dkv)]
            };
            let kv_copies = rows.iter().filter(|&&r| !LowerCx::attention_reads_kv_views(v, lanes, d, Some(r))).count();
            assert_eq!(n(&view), n(&plain) + kv_copies, "{} [{}]: q read in place, k and v {kv_copies} copies", view.name, v.describe());
        }
    }
}

#[test]
fn softmax_rows() {
    for &(r, d) in &[(1, 1), (7, 33), (3, 1000), (64, 64)] {
        run(Case::build(&format!("softmax {r}x{d}"), TOL_F32, WeightStore::new(), |b, ins, rng| {
            let x = rand_input(b, ins, rng, "x", &[r, d], 3.0);
            let y = b.softmax(x);
            b.output("y", y);
        }));
    }
}

#[test]
fn rms_norm_forms() {
    for &(rows, d, group, plus_one, affine) in &[
        (1, 1, 1, false, true),
        (5, 64, 64, true, true),
        (3, 96, 32, false, true),
        (9, 130, 130, false, false),
        (2, 2048, 256, true, true),
        // Whole vec4s without a scale, and rows that leave part of the last subgroup-per-row
        // workgroup idle (the CPU adapters' rms_sg4).
        (4, 128, 128, false, false),
        (11, 40, 8, false, true),
        // Groups of 64 and more and at least 16K values (rows copied into a texture on CPU
        // adapters: rms_sg4 with ROW_TEX = 1), with w, 1 + w and no scale, and rows that leave part of a
        // workgroup idle.
        (100, 192, 64, true, true),
        (40, 512, 512, false, true),
        (66, 256, 256, false, false),
    ] {
        let name = format!("rms_norm {rows}x{d} group{group} plus_one{plus_one} affine{affine}");
        let mut ws = WeightStore::new();
        let mut rng = Rng::new(hash(&name));
        rand_weight(&mut ws, &mut rng, "w", &[group], DType::BF16, 0.5);
        let case = Case::build(&name, TOL_F32, ws, |b, ins, rng| {
            let x = rand_input(b, ins, rng, "x", &[rows, d], 2.0);
            let w = if affine { Some(b.weight("w", &[group]).unwrap()) } else { None };
            let y = b.rms_norm(x, w, group, 1e-6, plus_one).unwrap();
            b.output("y", y);
        });
        // rms_sg4 takes every group of whole vec4s, from textures or buffers.
        run_norm(case, "rms_sg4", |_| group % 4 == 0);
    }
}

/// RMSNorm whose scale is a graph input or a computed value, not a weight: CPU adapters copy a
/// weight's scale into its texture once, an input's once per run and a computed one before each
/// use; all three must read the values of this run.
#[test]
fn rms_norm_scale_from_an_input_or_computed() {
    for computed in [false, true] {
        let name = format!("rms_norm scale computed{computed}");
        run(Case::build(&name, TOL_F32, WeightStore::new(), |b, ins, rng| {
            let x = rand_input(b, ins, rng, "x", &[70, 256], 2.0);
            let w = rand_input(b, ins, rng, "w", &[256], 1.0);
            let w = if computed { b.unary(w, Unary::Silu) } else { w };
            let y = b.rms_norm(x, Some(w), 256, 1e-6, false).unwrap();
            b.output("y", y);
        }));
    }
}

#[test]
fn layer_norm_forms() {
    // d % 64 == 0 and 16K values: x (and w, b) read from copied textures on CPU adapters
    // (ln_sg4_tex).
    for &(rows, d, affine) in &[(1, 1, false), (4, 65, true), (3, 1024, false), (17, 96, true), (70, 256, true), (300, 64, true)] {
        let name = format!("layer_norm {rows}x{d} affine{affine}");
        let mut ws = WeightStore::new();
        let mut rng = Rng::new(hash(&name));
        rand_weight(&mut ws, &mut rng, "w", &[d], DType::F32, 1.0);
        rand_weight(&mut ws, &mut rng, "b", &[d], DType::F32, 1.0);
        let case = Case::build(&name, TOL_F32, ws, |b, ins, rng| {
            // An offset mean checks the two-pass variance.
            let x = rand_input(b, ins, rng, "x", &[rows, d], 2.0);
            let x = b.affine(x, 1.0, 3.0);
            let wb = if affine { Some((b.weight("w", &[d]).unwrap(), b.weight("b", &[d]).unwrap())) } else { None };
            let y = b.layer_norm(x, wb, 1e-6).unwrap();
            b.output("y", y);
        });
        // ln_sg4_tex reads x from its copied texture alone.
        run_norm(case, "ln_sg4_tex", |v| v.textures && v.copies && d % 64 == 0 && rows * d >= 16 * 1024);
    }
}

#[test]
fn modulate_and_gated_residual() {
    // d % 64 == 0 and 16K values: x read from a copied texture on CPU adapters (modulate_sg4 with ROW_TEX = 1).
    for &(bn, r, d, per_token) in &[(1, 1, 8, false), (2, 37, 64, false), (1, 19, 96, true), (3, 5, 130, true), (2, 45, 192, true)] {
        for norm in [NormKind::Rms, NormKind::Layer] {
            let name = format!("modulate b{bn} r{r} d{d} per_token{per_token} {norm:?}");
            let case = Case::build(&name, TOL_F32, WeightStore::new(), |b, ins, rng| {
                let x = rand_input(b, ins, rng, "x", &[bn, r, d], 2.0);
                let mr = if per_token { r } else { 1 };
                let sc = rand_input(b, ins, rng, "sc", &[bn, mr, d], 0.5);
                let sh = rand_input(b, ins, rng, "sh", &[bn, mr, d], 0.5);
                let g = rand_input(b, ins, rng, "g", &[if per_token { bn } else { 1 }, mr, d], 0.5);
                let y = rand_input(b, ins, rng, "y", &[bn, r, d], 1.0);
                let m = b.modulate(x, sc, sh, norm, 1e-6).unwrap();
                let o = b.gated_residual(m, g, y).unwrap();
                b.output("m", m);
                b.output("o", o);
            });
            // modulate_sg4 takes rows of whole vec4s (scale and shift as vec4s too).
            run_norm(case, "modulate_sg4", |_| d % 4 == 0);
        }
    }
}

/// On every variant, `fused` runs as many dispatches as `unfused` less `fewer`: the op folded into
/// a linear's epilogue runs none of its own.
fn assert_folded(fused: &Case, unfused: &Case, fewer: usize) {
    for v in variants() {
        let be = gpu().with_variants(v);
        let n = |c: &Case| be.compile_exec(&c.graph, &c.weights).unwrap().stats.dispatches;
        assert_eq!(n(fused), n(unfused) - fewer, "{} [{}]: the folded op runs no dispatch of its own", fused.name, v.describe());
    }
}

/// The op `kept` adds to `unfused` is not folded: one dispatch more on every variant.
fn assert_kept(kept: &Case, unfused: &Case) {
    for v in variants() {
        let be = gpu().with_variants(v);
        let n = |c: &Case| be.compile_exec(&c.graph, &c.weights).unwrap().stats.dispatches;
        assert_eq!(n(kept), n(unfused) + 1, "{} [{}]: this op keeps its own dispatch", kept.name, v.describe());
    }
}

/// `build(glu, shared)`: a producer with (`glu`) or without a GLU after it, its output also a
/// graph output where `shared`. Both GLU graphs match the CPU reference; the GLU folds into the
/// producer, except where the producer is read twice.
fn check_glu_fold(build: impl Fn(bool, bool) -> Case) {
    let (case, shared, unfused) = (build(true, false), build(true, true), build(false, false));
    case.check();
    shared.check();
    assert_folded(&case, &unfused, 0);
    assert_kept(&shared, &unfused);
}

/// An activation folded into the linear that produces its input (`backend/wgpu/epilogue.rs`):
/// every linear path (row blocks, subgroups, textures, GPU tiles) applies it after the bias.
/// The fused graph runs as many dispatches as the linear alone.
#[test]
fn linear_with_a_fused_activation() {
    let acts = [Unary::Silu, Unary::GeluTanh, Unary::GeluErf, Unary::Relu];
    for (i, &(m, k, n)) in [(1, 64, 8), (9, 64, 384), (37, 96, 130), (130, 33, 200)].iter().enumerate() {
        for (j, dt) in [DType::F32, DType::BF16].into_iter().enumerate() {
            // Each activation on every shape once over the two dtypes.
            for act in [acts[(i + 2 * j) % 4], acts[(i + 2 * j + 1) % 4]] {
                let name = format!("linear+{act:?} m{m} k{k} n{n} {}", dt.name());
                let mut ws = WeightStore::new();
                let mut rng = Rng::new(hash(&name) ^ 13);
                rand_weight(&mut ws, &mut rng, "l.weight", &[n, k], dt, 2.0 / (k as f32).sqrt());
                rand_weight(&mut ws, &mut rng, "l.bias", &[n], DType::F32, 0.5);
                let tol = if dt == DType::F32 { TOL_F32 } else { TOL_16 };
                let build = |fused: bool| {
                    Case::build(&name, tol, ws.clone(), |b, ins, rng| {
                        let x = rand_input(b, ins, rng, "x", &[m, k], 1.0);
                        let y = b.linear(x, "l", n, true).unwrap();
                        let y = if fused { b.unary(y, act) } else { y };
                        b.output("y", y);
                    })
                };
                let case = build(true);
                case.check();
                assert_folded(&case, &build(false), 0);
            }
        }
    }
}

/// A gated residual `x + g ⊙ linear(h)` folded into the linear (`backend/wgpu/epilogue.rs`), on
/// every linear path: the gate broadcast per batch (AdaLN per step), per token (joint mode) and
/// as a row of the stacked AdaLN values read in place, after a fused activation too. The fused
/// graph runs as many dispatches as the linear alone (plus the ada add and its unread rows).
#[test]
fn linear_with_a_fused_gated_residual() {
    for &(bn, t, k, n, per_token, ada, act) in &[
        (1, 9, 64, 64, false, true, false),
        (2, 5, 32, 40, true, false, false),
        (1, 37, 96, 130, false, false, true),
        (2, 70, 64, 48, true, true, true),
    ] {
        for dt in [DType::F32, DType::BF16] {
            let name = format!("linear+gated b{bn} t{t} k{k} n{n} per_token{per_token} ada{ada} act{act} {}", dt.name());
            let mut ws = WeightStore::new();
            let mut rng = Rng::new(hash(&name) ^ 17);
            rand_weight(&mut ws, &mut rng, "l.weight", &[n, k], dt, 1.0 / (k as f32).sqrt());
            rand_weight(&mut ws, &mut rng, "l.bias", &[n], DType::F32, 0.5);
            rand_weight(&mut ws, &mut rng, "blk.scale_shift_table", &[6, n], DType::F32, 0.5);
            let tol = if dt == DType::F32 { TOL_F32 } else { TOL_16 };
            let build = |fused: bool| {
                Case::build(&name, tol, ws.clone(), |b, ins, rng| {
                    let x = rand_input(b, ins, rng, "x", &[bn, t, n], 1.0);
                    let h = rand_input(b, ins, rng, "h", &[bn, t, k], 1.0);
                    let gr = if per_token { t } else { 1 };
                    let g = if ada {
                        let temb = rand_input(b, ins, rng, "temb", &[bn, gr, 6 * n], 0.5);
                        sgwam::model::ltx::timestep::ada_values(b, "blk.scale_shift_table", temb, 6, n).unwrap()[2]
                    } else {
                        rand_input(b, ins, rng, "g", &[if per_token { bn } else { 1 }, gr, n], 0.5)
                    };
                    let l = b.linear(h, "l", n, true).unwrap();
                    let l = if act { b.unary(l, Unary::GeluTanh) } else { l };
                    let y = if fused { b.gated_residual(x, g, l).unwrap() } else { l };
                    b.output("y", y);
                    if !fused && ada {
                        b.output("g", g);
                    }
                })
            };
            let case = build(true);
            case.check();
            // Without the gated residual, the AdaLN gate row is an output there: a copy, where
            // the fused linear reads it in place.
            assert_folded(&case, &build(false), usize::from(ada));
        }
    }
}

/// A GLU `act(gate) ⊙ up` folded into the up projection (`backend/wgpu/epilogue.rs`), as the
/// Qwen3.5 SwiGLU MLP and T5's gated GELU build it: the gate a linear made first, or a graph
/// input; with and without bias; on every linear path. The fused graph runs as many dispatches
/// as the two linears alone (one fewer where the gate linear runs inside the up linear too).
#[test]
fn linear_with_a_fused_glu() {
    for &(m, k, n, act, gate_input) in &[
        (1, 64, 96, Unary::Silu, false),
        (9, 32, 40, Unary::GeluTanh, false),
        (37, 96, 130, Unary::Silu, true),
        (130, 64, 200, Unary::GeluTanh, false),
    ] {
        for dt in [DType::F32, DType::BF16] {
            let name = format!("linear+glu {act:?} m{m} k{k} n{n} gate_input{gate_input} {}", dt.name());
            let mut ws = WeightStore::new();
            let mut rng = Rng::new(hash(&name) ^ 19);
            for l in ["gate", "up"] {
                rand_weight(&mut ws, &mut rng, &format!("{l}.weight"), &[n, k], dt, 1.5 / (k as f32).sqrt());
                rand_weight(&mut ws, &mut rng, &format!("{l}.bias"), &[n], DType::F32, 0.5);
            }
            let tol = if dt == DType::F32 { TOL_F32 } else { TOL_16 };
            let build = |fused: bool| {
                Case::build(&name, tol, ws.clone(), |b, ins, rng| {
                    let x = rand_input(b, ins, rng, "x", &[m, k], 1.0);
                    let g = if gate_input { rand_input(b, ins, rng, "g", &[m, n], 1.5) } else { b.linear(x, "gate", n, true).unwrap() };
                    let u = b.linear(x, "up", n, !gate_input).unwrap();
                    if fused {
                        let y = b.glu(g, u, act).unwrap();
                        b.output("y", y);
                    } else {
                        b.output("g", g);
                        b.output("u", u);
                    }
                })
            };
            let case = build(true);
            case.check();
            // With the GPU tiling's linear fusions the gate linear also runs inside the up
            // linear (`glu_pair.rs`, `ops_glu_pair`): one dispatch fewer than the two apart.
            let unfused = build(false);
            for v in variants() {
                let be = gpu().with_variants(v);
                let n = |c: &Case| be.compile_exec(&c.graph, &c.weights).unwrap().stats.dispatches;
                let fewer = usize::from(v.fuses_linears() && !gate_input);
                assert_eq!(n(&case), n(&unfused) - fewer, "{name} [{}]: the GLU runs no dispatch of its own", v.describe());
            }
        }
    }
}

/// An activation folded into the RMSNorm that produces its input (`backend/wgpu/epilogue.rs`), as
/// the LTX VAE's norm → SiLU: per row and per head group, w and 1 + w, with and without affine,
/// on every norm kernel (subgroup rows, invocation rows, workgroup rows). The fused graph runs as
/// many dispatches as the norm alone.
#[test]
fn rms_norm_with_a_fused_activation() {
    for &(rows, d, group, plus_one, affine, act) in &[
        (5, 64, 64, false, true, Unary::Silu),
        (33, 96, 32, true, true, Unary::GeluTanh),
        (7, 30, 30, false, false, Unary::Silu),
        (130, 128, 128, false, true, Unary::Relu),
        (65, 256, 256, true, true, Unary::Silu),
    ] {
        let name = format!("rms_norm+{act:?} {rows}x{d} group{group} plus_one{plus_one} affine{affine}");
        let mut ws = WeightStore::new();
        let mut rng = Rng::new(hash(&name) ^ 23);
        rand_weight(&mut ws, &mut rng, "n.weight", &[group], DType::F32, 0.5);
        let build = |fused: bool| {
            Case::build(&name, TOL_F32, ws.clone(), |b, ins, rng| {
                let x = rand_input(b, ins, rng, "x", &[rows, d], 2.0);
                let w = if affine { Some(b.weight("n.weight", &[group]).unwrap()) } else { None };
                let y = b.rms_norm(x, w, group, 1e-6, plus_one).unwrap();
                let y = if fused { b.unary(y, act) } else { y };
                b.output("y", y);
            })
        };
        let case = build(true);
        case.check();
        assert_folded(&case, &build(false), 0);
    }
}

/// A GLU act(a) ⊙ norm(x) folded into the RMSNorm that makes its b (`backend/wgpu/epilogue.rs`),
/// as Qwen3.5's Gated DeltaNet output (per-head norm, then ⊙ silu(z)): per-head and whole-row
/// norms, w and 1 + w, below and above the row kernels' texture threshold (16K values, copied x),
/// on every norm kernel. The fused graph runs as many dispatches as the norm alone; a norm read
/// by another op too keeps its GLU dispatch.
#[test]
fn rms_norm_with_a_fused_glu() {
    for &(rows, d, group, plus_one, affine, act) in &[
        (9, 64, 16, false, true, Unary::Silu),
        (33, 96, 96, true, true, Unary::Sigmoid),
        (7, 30, 30, false, false, Unary::Silu),
        (130, 256, 128, false, true, Unary::Silu),
    ] {
        let name = format!("rms_norm+glu {act:?} {rows}x{d} group{group} plus_one{plus_one} affine{affine}");
        let mut ws = WeightStore::new();
        let mut rng = Rng::new(hash(&name) ^ 29);
        rand_weight(&mut ws, &mut rng, "n.weight", &[group], DType::F32, 0.5);
        let build = |glu: bool, shared: bool| {
            Case::build(&name, TOL_F32, ws.clone(), |b, ins, rng| {
                let z = rand_input(b, ins, rng, "z", &[rows, d], 2.0);
                let x = rand_input(b, ins, rng, "x", &[rows, d], 2.0);
                let z = b.unary(z, Unary::Relu); // a computed a, not an input
                let w = if affine { Some(b.weight("n.weight", &[group]).unwrap()) } else { None };
                let n = b.rms_norm(x, w, group, 1e-6, plus_one).unwrap();
                let y = if glu { b.glu(z, n, act).unwrap() } else { n };
                b.output("y", y);
                b.output("a", z); // run in every graph, so the counts differ by the GLU alone
                if shared {
                    b.output("n", n);
                }
            })
        };
        check_glu_fold(build);
    }
}

/// Rope tables `cos` and `sin` [rows, len, half] of random angles (0..100 rad), as graph inputs.
fn rope_tables(b: &mut GraphBuilder, ins: &mut Tensors, rng: &mut Rng, rows: usize, len: usize, half: usize) -> (Var, Var) {
    let ang: Vec<f32> = (0..rows * len * half).map(|_| rng.uniform() * 100.0).collect();
    let shape = [rows, len, half];
    ins.insert("cos".into(), Tensor::new(&shape, ang.iter().map(|a| a.cos()).collect()).unwrap());
    ins.insert("sin".into(), Tensor::new(&shape, ang.iter().map(|a| a.sin()).collect()).unwrap());
    (b.input("cos", &shape, DType::F32), b.input("sin", &shape, DType::F32))
}

/// A rope folded into the RMSNorm that makes its x (`backend/wgpu/epilogue.rs`): interleaved, as
/// the LTX DiT's and the action expert's qk-norm → rope, and rotate-half, as Qwen3.5's q/k-norm
/// → partial rope: a norm over the whole row or per head, several heads, a leading pass-through
/// offset, batched tables, w and 1 + w, below and above the row kernels' texture threshold (16K
/// values, copied x), on every norm kernel. The fused graph runs as many dispatches as the norm
/// alone; a rotate-half rope whose pairs would split a vec4 or a norm row, and a norm with
/// another reader, keep their own rope dispatch.
#[test]
fn rms_norm_with_a_fused_rope() {
    // (batch, len, heads, head_dim, norm group, offset, rot dims, batched tables, plus_one)
    let cases = [
        (2, 9, 2, 32, 64, 0, 32, false, false),    // the action expert: norm over D, 1D rope
        (1, 30, 1, 64, 64, 4, 60, false, true),    // LTX video: leading dims pass through
        (2, 7, 4, 16, 16, 2, 12, true, false),     // per-head norm, partial rotation
        (2, 40, 1, 256, 256, 2, 254, true, false), // 20480 values: x through a copied texture
        (1, 65, 2, 128, 256, 0, 128, false, true), // 16640 values, norm over two heads
        (1, 70, 2, 256, 256, 0, 64, false, true),  // Qwen3.5: per-head q-norm (1 + w), 64 of 256 rotated
        (2, 9, 4, 32, 32, 8, 16, true, false),     // per-head norm, an offset, batched tables
    ];
    for &(bn, l, h, d, group, off, rot, batched, plus_one) in &cases {
        let name = format!("rms_norm+rope b{bn} l{l} h{h} d{d} group{group} off{off} rot{rot} batched{batched} plus_one{plus_one}");
        let mut ws = WeightStore::new();
        let mut rng = Rng::new(hash(&name) ^ 29);
        rand_weight(&mut ws, &mut rng, "n.weight", &[group], DType::F32, 0.5);
        let build = |pairing: RopePairing, fused: bool| {
            Case::build(&name, TOL_F32, ws.clone(), |b, ins, rng| {
                let (c, s) = rope_tables(b, ins, rng, if batched { bn } else { 1 }, l, rot / 2);
                let x = rand_input(b, ins, rng, "x", &[bn, l, h * d], 2.0);
                let w = b.weight("n.weight", &[group]).unwrap();
                let y = b.rms_norm(x, Some(w), group, 1e-6, plus_one).unwrap();
                let cfg = RopeCfg { pairing, n_heads: h, head_dim: d, rot_offset: off, rot_dims: rot };
                let y = if fused { b.rope(y, c, s, cfg).unwrap() } else { y };
                b.output("y", y);
            })
        };
        let case = build(RopePairing::Interleaved, true);
        case.check();
        assert_folded(&case, &build(RopePairing::Interleaved, false), 0);
        // Rotate-half pairs lie rot/2 apart: folded where norm rows hold whole heads and a vec4
        // and its partner's lie in one half (offsets, head dims and rot/2 of multiples of 4).
        let half = build(RopePairing::Half, true);
        half.check();
        let unfused = build(RopePairing::Half, false);
        if group % d == 0 && d % 4 == 0 && off % 4 == 0 && rot % 8 == 0 {
            assert_folded(&half, &unfused, 0);
            continue;
        }
        assert_kept(&half, &unfused);
    }
    // The norm's output also read by the graph: the rope runs on its own.
    let case = Case::build("rms_norm+rope, norm also an output", TOL_F32, WeightStore::new(), |b, ins, rng| {
        let (c, s) = rope_tables(b, ins, rng, 1, 9, 16);
        let x = rand_input(b, ins, rng, "x", &[1, 9, 64], 2.0);
        let n = b.rms_norm(x, None, 64, 1e-6, false).unwrap();
        let cfg = RopeCfg { pairing: RopePairing::Interleaved, n_heads: 2, head_dim: 32, rot_offset: 0, rot_dims: 32 };
        let y = b.rope(n, c, s, cfg).unwrap();
        b.output("n", n);
        b.output("y", y);
    });
    case.check();
    let exec = gpu().compile_exec(&case.graph, &case.weights).unwrap();
    assert_eq!(exec.stats.dispatches - exec.stats.copies, 2, "the norm and its rope: two dispatches");
}

/// An RMSNorm reads its x in place where x is a view of whole rows at one stride (`views.rs`,
/// `Views::rows`): Qwen3.5's gated attention slices q out of q_proj's [B, L, H, 2·hd] as
/// [B, L, H, hd] and norms it per head (1 + w), then, through a reshape, the rotate-half rope
/// folds in (no rope dispatch). One case norms the second half instead (an offset of hd). Head
/// dims 64 and 256 (vec4 rows: `rms_sg4` from the buffer; 256 is large enough that lavapipe's
/// own variant copies q into a texture instead) and 30 (the per-row kernels); the gate slice
/// beside it is an output, so it stays a copy. Every variant and the adapter's own against the
/// reference; the q slice runs nothing: one dispatch more than the norm of a plain q, the gate's
/// copy.
#[test]
fn rms_norm_reads_sliced_rows_in_place() {
    // (batch, len, heads, head_dim, rot dims, the second half normed)
    let cases = [(1, 9, 2, 64, 32, false), (2, 40, 2, 256, 64, false), (1, 7, 3, 30, 0, false), (2, 5, 2, 64, 16, true)];
    for &(bn, l, h, d, rot, second) in &cases {
        let name = format!("rms_norm of q sliced from [q | gate] b{bn} l{l} h{h} d{d} rot{rot} second{second}");
        let mut ws = WeightStore::new();
        let mut rng = Rng::new(hash(&name) ^ 31);
        rand_weight(&mut ws, &mut rng, "q_norm.weight", &[d], DType::F32, 0.5);
        let build = |view: bool| {
            Case::build(&name, TOL_F32, ws.clone(), |b, ins, rng| {
                // The tables first: a rope folds into a norm only where they exist before it.
                let tables = (rot > 0).then(|| rope_tables(b, ins, rng, 1, l, rot / 2));
                let q = if view {
                    let qg = rand_input(b, ins, rng, "qg", &[bn, l, h, 2 * d], 2.0);
                    let (q0, g0) = if second { (d, 0) } else { (0, d) };
                    let gate = b.slice(qg, 3, g0, d).unwrap();
                    b.output("gate", gate);
                    b.slice(qg, 3, q0, d).unwrap()
                } else {
                    rand_input(b, ins, rng, "q", &[bn, l, h, d], 2.0)
                };
                let w = b.weight("q_norm.weight", &[d]).unwrap();
                let y = b.rms_norm(q, Some(w), d, 1e-6, true).unwrap();
                let mut y = b.reshape(y, &[bn, l, h * d]).unwrap();
                if let Some((c, s)) = tables {
                    let cfg = RopeCfg { pairing: RopePairing::Half, n_heads: h, head_dim: d, rot_offset: 0, rot_dims: rot };
                    y = b.rope(y, c, s, cfg).unwrap();
                }
                b.output("y", y);
            })
        };
        let (view, plain) = (build(true), build(false));
        view.check();
        // (The texture variants copy a large plain q into a texture: counted below.)
        for v in variants().into_iter().filter(|v| !v.textures) {
            let be = gpu().with_variants(v);
            let n = |c: &Case| be.compile_exec(&c.graph, &c.weights).unwrap().stats.dispatches;
            assert_eq!(n(&view), n(&plain) + 1, "{} [{}]: the q slice runs nothing, the gate's is a copy", view.name, v.describe());
        }
        // lavapipe's own variant (textures, device copies): the gate's slice, and q's too where a
        // plain q would go through the norm's copied texture (`norm_reads_views`: faster there
        // than reading the view's rows from the buffer); no rope dispatch; the subgroup norm on
        // vec4 rows.
        let (v, lanes, rows) = cpu_adapter_kernels(&view);
        let slices: u64 = rows.iter().filter(|r| r.op == "slice").map(|r| r.dispatches).sum();
        let in_place = sgwam::backend::wgpu::kernels::LowerCx::norm_reads_views(v, d, bn * l * h * d);
        assert_eq!(in_place, !(v.copies && d == 256), "{} [{}]: only the large q copies", view.name, v.describe());
        assert_eq!(slices, if in_place { 1 } else { 2 }, "{} [{}]: ran {rows:?}", view.name, v.describe());
        assert!(!rows.iter().any(|r| r.op == "rope"), "{}: the rope folds into the norm through the reshape: ran {rows:?}", view.name);
        let sg4 = kernel_names(&rows).contains(&"rms_sg4");
        assert_eq!(sg4, lanes.is_some() && d % 4 == 0, "{}: rms_sg4 on the CPU adapter (lanes {lanes:?})", view.name);
    }
}

/// One RMSNorm for q and k (`ltx::transformer::self_qkv`): the DiT's and the action expert's
/// norm_q and norm_k over the [q | k] part of one [q | k | v] projection, their rows read in
/// place at two levels of strides (d apart in a token, tokens 3·d apart: `views.rs`,
/// `row_levels`), each scaled by its own weight row (stacked: `weight_rows`), the interleaved rope
/// folded in over q and k as two "heads". Against the two norms apart (`k_leaves`): the CPU
/// reference bit for bit, every variant within TOL_F32, and one dispatch fewer (two where the
/// ropes run on their own: d = 30, off every vec4). The cases: the action expert's per-head
/// rope, LTX video's rope over all of d with pass-through dims, a width off vec4s (the per-row
/// kernels), and a large [q | k] (40K values) that lavapipe's own variant copies into the norm's
/// texture, with w's two rows in a texture too.
#[test]
fn one_rms_norm_for_q_and_k_of_one_qkv() {
    use sgwam::backend::cpu::CpuBackend;
    use sgwam::backend::wgpu::kernels::LowerCx;
    use sgwam::backend::Backend;
    use sgwam::model::ltx::transformer::self_qkv;
    // (batch, len, d, attention heads, rope heads, rope offset, rope dims, batched tables)
    let cases = [
        (2, 9, 64, 2, 2, 0, 32, false),  // the action expert: per-head 1D rope
        (1, 30, 64, 2, 1, 4, 60, false), // LTX video: one rope over d, 4 dims pass through
        (1, 7, 30, 3, 1, 0, 30, false),  // d % 4 != 0: the per-row kernels, ropes apart
        (2, 40, 256, 4, 4, 0, 64, true), // 40960 values of [q | k]: lavapipe copies them
    ];
    for (bn, l, d, heads, rh, off, rot, batched) in cases {
        let name = format!("one rms_norm for q and k b{bn} l{l} d{d} heads{heads} rope {rh}x{} off{off} rot{rot}", d / rh);
        let mut ws = WeightStore::new();
        let mut rng = Rng::new(hash(&name) ^ 37);
        for p in ["a.to_q", "a.to_k", "a.to_v"] {
            rand_weight(&mut ws, &mut rng, &format!("{p}.weight"), &[d, d], DType::F32, 1.0 / (d as f32).sqrt());
            rand_weight(&mut ws, &mut rng, &format!("{p}.bias"), &[d], DType::F32, 0.5);
        }
        rand_weight(&mut ws, &mut rng, "a.norm_q.weight", &[d], DType::F32, 0.5);
        rand_weight(&mut ws, &mut rng, "a.norm_k.weight", &[d], DType::F32, 0.5);
        let build = |apart: bool| {
            Case::build(&name, TOL_F32, ws.clone(), |b, ins, rng| {
                let (c, s) = rope_tables(b, ins, rng, if batched { bn } else { 1 }, l, rot / 2);
                let x = rand_input(b, ins, rng, "x", &[bn, l, d], 1.0);
                let cfg = RopeCfg { pairing: RopePairing::Interleaved, n_heads: rh, head_dim: d / rh, rot_offset: off, rot_dims: rot };
                let (q, k, v) = self_qkv(b, "a", x, d, Some((c, s, cfg)), apart).unwrap();
                let acfg = AttnCfg {
                    n_heads: heads,
                    n_kv_heads: heads,
                    head_dim: d / heads,
                    scale: 0.3,
                    causal: false,
                    mask: MaskKind::None,
                    two_segments: false,
                };
                let y = b.attention(q, k, v, None, None, acfg).unwrap();
                b.output("y", y);
            })
        };
        let (joint, apart) = (build(false), build(true));
        let norms = |c: &Case| c.graph.nodes.iter().filter(|n| n.op.kind() == "rms_norm").count();
        assert_eq!((norms(&joint), norms(&apart)), (1, 2), "{name}: one norm for q and k");
        let run_cpu = |c: &Case| CpuBackend.compile(&c.graph, &c.weights).and_then(|mut e| e.run(&c.inputs)).unwrap();
        assert_eq!(run_cpu(&joint)["y"].f32().unwrap(), run_cpu(&apart)["y"].f32().unwrap(), "{name}: the CPU reference, bit for bit");
        joint.check();
        // Folded where the norm's rows and the rope's pairs lie in whole vec4s of one row.
        let folds = d % 4 == 0;
        let lanes = gpu().gpu.adapter.broadcast_lanes();
        for v in variants() {
            let be = gpu().with_variants(v);
            let n = |c: &Case| be.compile_exec(&c.graph, &c.weights).unwrap().stats.dispatches as i64;
            // Slices copied where the variant reads no views: q and k apart, [q | k] joint
            // (`norm_reads_views`: each copy then also fills the norm's texture); k joint, where
            // the attention's texture copy cannot read it (`attention_reads_kv_views`); v is a
            // view or a copy in both.
            let copied = |norm_values: usize| !LowerCx::norm_reads_views(v, d, norm_values) as i64;
            let reads = |rows| LowerCx::attention_reads_kv_views(v, lanes, d / heads, Some(rows)) as i64;
            let k_view = reads((d, 2 * d));
            let fewer = 1 + (!folds) as i64 + 2 * (2 * copied(bn * l * d) - copied(2 * bn * l * d)) - (1 - k_view);
            assert_eq!(n(&apart) - n(&joint), fewer, "{name} [{}]: one norm (and rope) dispatch fewer", v.describe());
        }
        let (v, lanes, rows) = cpu_adapter_kernels(&joint);
        let ran = kernel_names(&rows);
        assert_eq!(ran.iter().filter(|&&k| k.starts_with("rms")).count(), 1, "{name}: one norm on lavapipe: ran {ran:?}");
        assert_eq!(!ran.iter().any(|k| k.starts_with("rope")), folds, "{name}: the rope folds into the norm: ran {ran:?}");
        assert_eq!(ran.contains(&"rms_sg4"), lanes.is_some() && d % 4 == 0, "{name} [{}]: rms_sg4 on vec4 rows: ran {ran:?}", v.describe());
    }
}

/// Qwen3.5's gated attention on one [q·gate | k | v] projection (`qwen3_5::text`, q_proj,
/// k_proj and v_proj as one linear): q's rows read in place by its norm at two levels of strides
/// (heads 2·hd apart, tokens a whole row apart), k's likewise where there are several kv heads,
/// v by the attention, and the gate copied straight out of the projection by its slice, through
/// the [q·gate] slice and the reshape, which run nothing (`Views::strided`); columns before
/// q·gate put the views at an offset, on and off vec4s. Against the CPU
/// reference on every variant; without textures (the GPU variants), exactly the dispatches of
/// the same graph on q·gate, k and v given apart.
#[test]
fn qwen_attention_reads_q_gate_k_and_v_of_one_projection() {
    // (batch, len, heads, kv heads, head_dim, rot dims, columns before q·gate)
    let cases = [(1, 9, 2, 1, 64, 16, 0), (2, 7, 4, 2, 32, 32, 8), (1, 5, 3, 3, 30, 0, 3)];
    for (bn, l, nh, nkv, hd, rot, lead) in cases {
        let name = format!("qwen attention of one qkv b{bn} l{l} h{nh} kv{nkv} d{hd} rot{rot} lead{lead}");
        let mut ws = WeightStore::new();
        let mut rng = Rng::new(hash(&name) ^ 41);
        rand_weight(&mut ws, &mut rng, "q_norm.weight", &[hd], DType::F32, 0.5);
        rand_weight(&mut ws, &mut rng, "k_norm.weight", &[hd], DType::F32, 0.5);
        let build = |joined: bool| {
            Case::build(&name, TOL_F32, ws.clone(), |b, ins, rng| {
                let tables = (rot > 0).then(|| rope_tables(b, ins, rng, 1, l, rot / 2));
                let (qg, k, v) = if joined {
                    let x = rand_input(b, ins, rng, "qkv", &[bn, l, lead + (2 * nh + 2 * nkv) * hd], 1.0);
                    let qg = b.slice(x, 2, lead, 2 * nh * hd).unwrap();
                    (
                        b.reshape(qg, &[bn, l, nh, 2 * hd]).unwrap(),
                        b.slice(x, 2, lead + 2 * nh * hd, nkv * hd).unwrap(),
                        b.slice(x, 2, lead + (2 * nh + nkv) * hd, nkv * hd).unwrap(),
                    )
                } else {
                    let qg = rand_input(b, ins, rng, "qg", &[bn, l, nh, 2 * hd], 1.0);
                    (qg, rand_input(b, ins, rng, "k", &[bn, l, nkv * hd], 1.0), rand_input(b, ins, rng, "v", &[bn, l, nkv * hd], 1.0))
                };
                let q = b.slice(qg, 3, 0, hd).unwrap();
                let gate = b.slice(qg, 3, hd, hd).unwrap();
                let gate = b.reshape(gate, &[bn, l, nh * hd]).unwrap();
                let w = b.weight("q_norm.weight", &[hd]).unwrap();
                let q = b.rms_norm(q, Some(w), hd, 1e-6, true).unwrap();
                let mut q = b.reshape(q, &[bn, l, nh * hd]).unwrap();
                let w = b.weight("k_norm.weight", &[hd]).unwrap();
                let mut k = b.rms_norm(k, Some(w), hd, 1e-6, true).unwrap();
                if let Some((c, s)) = tables {
                    let cfg = |n_heads| RopeCfg { pairing: RopePairing::Half, n_heads, head_dim: hd, rot_offset: 0, rot_dims: rot };
                    q = b.rope(q, c, s, cfg(nh)).unwrap();
                    k = b.rope(k, c, s, cfg(nkv)).unwrap();
                }
                let cfg = AttnCfg {
                    n_heads: nh,
                    n_kv_heads: nkv,
                    head_dim: hd,
                    scale: (hd as f32).powf(-0.5),
                    causal: true,
                    mask: MaskKind::None,
                    two_segments: false,
                };
                let o = b.attention(q, k, v, None, None, cfg).unwrap();
                let o = b.glu(gate, o, Unary::Sigmoid).unwrap();
                b.output("o", o);
            })
        };
        let (joined, apart) = (build(true), build(false));
        joined.check();
        for v in variants().into_iter().filter(|v| !v.textures) {
            let be = gpu().with_variants(v);
            let n = |c: &Case| be.compile_exec(&c.graph, &c.weights).unwrap().stats.dispatches;
            assert_eq!(n(&joined), n(&apart), "{name} [{}]: the slices of the projection run nothing but the gate's copy", v.describe());
        }
        cpu_adapter_kernels(&joined);
    }
}

/// `ada_values`' rows read in place (`backend/wgpu/views.rs`): temb [B, T, 6·d] plus the table,
/// six slices feeding modulate (RMS and LayerNorm), gated_residual, a broadcast binary and, for
/// one row, a unary (so that row stays a copy). Per-step AdaLN (T = 1), per-token (T > 1, joint mode) and a width off
/// every tile.
#[test]
fn ada_rows_read_in_place_by_modulate_and_gated_residual() {
    for &(bn, t, d) in &[(1, 1, 64), (2, 5, 24), (1, 7, 130), (2, 1, 8), (2, 65, 128)] {
        let name = format!("ada rows b{bn} t{t} d{d}");
        let mut ws = WeightStore::new();
        let mut rng = Rng::new(hash(&name) ^ 11);
        rand_weight(&mut ws, &mut rng, "blk.scale_shift_table", &[6, d], DType::F32, 0.5);
        let case = Case::build(&name, TOL_F32, ws, |b, ins, rng| {
            let x = rand_input(b, ins, rng, "x", &[bn, t, d], 2.0);
            let temb = rand_input(b, ins, rng, "temb", &[bn, t, 6 * d], 0.5);
            let y = rand_input(b, ins, rng, "y", &[bn, t, d], 1.0);
            let m = sgwam::model::ltx::timestep::ada_values(b, "blk.scale_shift_table", temb, 6, d).unwrap();
            let n1 = b.modulate(x, m[1], m[0], NormKind::Rms, 1e-6).unwrap();
            let r1 = b.gated_residual(x, m[2], n1).unwrap();
            let n2 = b.modulate(r1, m[4], m[3], NormKind::Layer, 1e-6).unwrap();
            let r2 = b.gated_residual(y, m[5], n2).unwrap();
            let z = b.add(r2, m[5]).unwrap();
            let s = b.unary(m[4], Unary::Silu);
            let z = b.binary(s, z, Binary::Mul).unwrap();
            b.output("r1", r1);
            b.output("z", z);
        });
        case.check();
        // The ada add, the one copied slice (m[4], for the unary), 2 modulates, 2 gated
        // residuals, the add, the unary, the mul: the other five slices run no dispatch.
        // Without device copies (CPU adapters copy x of a modulate into a texture where its rows
        // allow, and the copied slice's rows by the copy engine), so that every copy is a dispatch.
        let exec = gpu().with_variants(Variants { copies: false, ..gpu().variants }).compile_exec(&case.graph, &case.weights).unwrap();
        assert_eq!(exec.stats.copies, 0);
        assert_eq!(exec.stats.dispatches, 9, "{name}: five of six slices are views");
    }
}

/// Both pairings at the models' shapes and off them. Every span of whole vec4s (head_dim, offset
/// and rot (interleaved) or rot/2 multiples of 4) runs `rope_rows4`, any other the value-by-value
/// rope: token rows of 4 to 384 vec4s (several rows a workgroup, a row over six), a rotated span
/// after and before pass-through dims, batched tables and shared ones over a batch of 2.
#[test]
fn rope_variants() {
    // (pairing, batch, len, heads, head_dim, offset, rot dims, batched tables)
    let cases = [
        (RopePairing::Half, 1, 11, 4, 64, 0, 16, false),        // Qwen3.5 text: partial 25%
        (RopePairing::Half, 2, 7, 2, 32, 0, 32, true),          // vision 2D: whole head
        (RopePairing::Interleaved, 1, 30, 1, 64, 4, 60, false), // LTX 3D: D % 6 leading dims pass
        (RopePairing::Interleaved, 2, 9, 2, 16, 0, 16, false),  // action 1D
        (RopePairing::Half, 1, 1, 1, 2, 0, 2, false),
        (RopePairing::Half, 1, 3, 3, 512, 8, 256, false),     // a head over two workgroups
        (RopePairing::Interleaved, 2, 5, 3, 32, 8, 16, true), // pass-through on both sides
        (RopePairing::Half, 1, 6, 5, 24, 4, 12, false),       // rot/2 = 6: value by value
        (RopePairing::Interleaved, 1, 5, 2, 16, 4, 6, false), // rot = 6: value by value
    ];
    for &(pairing, bn, l, h, d, off, rot, batched) in &cases {
        let name = format!("rope {pairing:?} b{bn} l{l} h{h} d{d} off{off} rot{rot} batched{batched}");
        let case = Case::build(&name, TOL_F32, WeightStore::new(), |b, ins, rng| {
            let x = rand_input(b, ins, rng, "x", &[bn, l, h * d], 1.0);
            let (c, s) = rope_tables(b, ins, rng, if batched { bn } else { 1 }, l, rot / 2);
            let cfg = RopeCfg { pairing, n_heads: h, head_dim: d, rot_offset: off, rot_dims: rot };
            let y = b.rope(x, c, s, cfg).unwrap();
            b.output("y", y);
        });
        let (_, _, rows) = cpu_adapter_kernels(&case);
        let pairs = if pairing == RopePairing::Interleaved { rot } else { rot / 2 };
        let vec4s = [d, off, pairs].iter().all(|v| v % 4 == 0);
        assert_eq!(kernel_names(&rows), [if vec4s { "rope_rows4" } else { "rope" }], "{name}");
        run(case);
    }
}

/// A rope reads its x in place where x is a view of whole token rows at one stride (`views.rs`,
/// `Views::rows`): the vision tower cuts q, k and v out of one qkv projection [B, L, 3·D] and
/// ropes q and k. Both pairings, batched tables, a batch of 2; v is also an output, so it stays
/// a copy. Every variant against the reference; the q and k slices run nothing: one dispatch
/// more than two ropes of plain inputs (v's copy). `lead` columns before q put the views off
/// whole vec4s: those ropes run value by value, the others in vec4s (`rope_rows4`).
#[test]
fn rope_reads_sliced_rows_in_place() {
    // (pairing, batch, len, heads, head_dim, rot dims, batched tables, lead)
    let cases = [
        (RopePairing::Half, 1, 11, 2, 32, 32, false, 0),
        (RopePairing::Interleaved, 2, 9, 3, 16, 12, true, 0),
        (RopePairing::Interleaved, 2, 9, 3, 16, 16, true, 0),
        (RopePairing::Half, 1, 7, 2, 32, 32, false, 2),
    ];
    for &(pairing, bn, l, h, d, rot, batched, lead) in &cases {
        let name = format!("rope of q and k sliced from qkv {pairing:?} b{bn} l{l} h{h} d{d} rot{rot} batched{batched} lead{lead}");
        let dm = h * d;
        let build = |view: bool| {
            Case::build(&name, TOL_F32, WeightStore::new(), |b, ins, rng| {
                let (c, s) = rope_tables(b, ins, rng, if batched { bn } else { 1 }, l, rot / 2);
                let (q, k) = if view {
                    let qkv = rand_input(b, ins, rng, "qkv", &[bn, l, lead + 3 * dm], 1.0);
                    let v = b.slice(qkv, 2, lead + 2 * dm, dm).unwrap();
                    b.output("v", v);
                    (b.slice(qkv, 2, lead, dm).unwrap(), b.slice(qkv, 2, lead + dm, dm).unwrap())
                } else {
                    (rand_input(b, ins, rng, "q", &[bn, l, dm], 1.0), rand_input(b, ins, rng, "k", &[bn, l, dm], 1.0))
                };
                let cfg = RopeCfg { pairing, n_heads: h, head_dim: d, rot_offset: 0, rot_dims: rot };
                let (q, k) = (b.rope(q, c, s, cfg).unwrap(), b.rope(k, c, s, cfg).unwrap());
                b.output("q", q);
                b.output("k", k);
            })
        };
        let (view, plain) = (build(true), build(false));
        view.check();
        for v in variants() {
            let be = gpu().with_variants(v);
            let n = |c: &Case| be.compile_exec(&c.graph, &c.weights).unwrap().stats.dispatches;
            assert_eq!(n(&view), n(&plain) + 1, "{} [{}]: the q and k slices run nothing, v's is a copy", view.name, v.describe());
        }
        let (_, _, rows) = cpu_adapter_kernels(&view);
        let pairs = if pairing == RopePairing::Interleaved { rot } else { rot / 2 };
        let rope = if pairs % 4 == 0 && lead % 4 == 0 { "rope_rows4" } else { "rope" };
        let ropes: u64 = rows.iter().filter(|r| r.kernel == rope).map(|r| r.dispatches).sum();
        assert_eq!(ropes, 2, "{}: q's and k's ropes are {rope}: ran {rows:?}", view.name);
    }
}

#[test]
fn elementwise_unary_glu_binary_affine() {
    let unaries = [Unary::Silu, Unary::GeluTanh, Unary::GeluErf, Unary::Sigmoid, Unary::Exp, Unary::Softplus, Unary::Relu, Unary::Neg];
    for u in unaries {
        run(Case::build(&format!("unary {u:?}"), TOL_F32, WeightStore::new(), |b, ins, rng| {
            let x = rand_input(b, ins, rng, "x", &[3, 333], 3.0);
            let y = b.unary(x, u);
            b.output("y", y);
        }));
    }
    for u in [Unary::Silu, Unary::GeluTanh] {
        run(Case::build(&format!("glu {u:?}"), TOL_F32, WeightStore::new(), |b, ins, rng| {
            let x = rand_input(b, ins, rng, "a", &[5, 77], 2.0);
            let y = rand_input(b, ins, rng, "b", &[5, 77], 2.0);
            let o = b.glu(x, y, u).unwrap();
            b.output("o", o);
        }));
    }
    let pairs: [(&[usize], &[usize]); 5] =
        [(&[4, 5], &[4, 5]), (&[2, 3, 7], &[7]), (&[2, 1, 7], &[1, 3, 1]), (&[1], &[6, 1]), (&[2, 3, 4, 5], &[3, 1, 5])];
    for (sa, sb) in pairs {
        for op in [Binary::Add, Binary::Sub, Binary::Mul, Binary::Div] {
            run(Case::build(&format!("binary {op:?} {sa:?} {sb:?}"), TOL_F32, WeightStore::new(), |b, ins, rng| {
                let x = rand_input(b, ins, rng, "a", sa, 1.0);
                let y = rand_input(b, ins, rng, "b", sb, 1.0);
                // Keep divisors away from 0.
                let y = if op == Binary::Div {
                    let e = b.unary(y, Unary::Exp);
                    b.affine(e, 1.0, 0.5)
                } else {
                    y
                };
                let o = b.binary(x, y, op).unwrap();
                b.output("o", o);
            }));
        }
    }
    run(Case::build("affine", TOL_F32, WeightStore::new(), |b, ins, rng| {
        let x = rand_input(b, ins, rng, "x", &[1001], 1.0);
        let y = b.affine(x, -0.7, 2.5);
        b.output("y", y);
    }));
}

#[test]
fn gather_all_dtypes() {
    for dt in [DType::F32, DType::F16, DType::BF16] {
        for &(v, d, n) in &[(1, 1, 1), (50, 7, 9), (300, 64, 33)] {
            let name = format!("gather {} v{v} d{d} n{n}", dt.name());
            let mut ws = WeightStore::new();
            let mut rng = Rng::new(hash(&name));
            rand_weight(&mut ws, &mut rng, "emb", &[v, d], dt, 1.0);
            run(Case::build(&name, 0.0, ws, |b, ins, rng| {
                let ids: Vec<i32> = (0..n).map(|_| rng.below(v) as i32).collect();
                ins.insert("ids".into(), Tensor::new_i32(&[1, n], ids).unwrap());
                let t = b.weight_packed("emb", &[v, d]).unwrap();
                let i = b.input("ids", &[1, n], DType::I32);
                let y = b.gather(t, i).unwrap();
                b.output("y", y);
            }));
        }
    }
}

#[test]
fn permute_slice_concat() {
    run(Case::build("permute [2,3,4,5] -> [0,2,1,3]", 0.0, WeightStore::new(), |b, ins, rng| {
        let x = rand_input(b, ins, rng, "x", &[2, 3, 4, 5], 1.0);
        let y = b.permute(x, &[0, 2, 1, 3]).unwrap();
        let z = b.permute(x, &[3, 1, 2, 0]).unwrap();
        b.output("y", y);
        b.output("z", z);
    }));
    run(Case::build("slice and concat", 0.0, WeightStore::new(), |b, ins, rng| {
        let x = rand_input(b, ins, rng, "x", &[3, 10, 7], 1.0);
        let y = rand_input(b, ins, rng, "y", &[3, 4, 7], 1.0);
        let s1 = b.slice(x, 1, 2, 5).unwrap();
        let s2 = b.slice(x, 2, 6, 1).unwrap();
        let c = b.concat(&[s1, y, x], 1).unwrap();
        let c2 = b.concat(&[x, x], 2).unwrap();
        b.output("s2", s2);
        b.output("c", c);
        b.output("c2", c2);
    }));
    // Innermost axes of multiples of 4 (the models' channel slices and concats): copied in vec4s
    // where both sides keep it contiguous and every stride and offset allows, else value by value
    // (a slice starting at 2, a permute that moves the innermost axis).
    run(Case::build("slice, concat and permute in vec4s", 0.0, WeightStore::new(), |b, ins, rng| {
        let x = rand_input(b, ins, rng, "x", &[3, 10, 12], 1.0);
        let y = rand_input(b, ins, rng, "y", &[3, 4, 12], 1.0);
        let s1 = b.slice(x, 2, 4, 8).unwrap(); // vec4s: offset 4
        let s2 = b.slice(x, 2, 2, 8).unwrap(); // offset 2: values
        let s3 = b.slice(x, 1, 3, 5).unwrap(); // vec4s: rows
        let c = b.concat(&[s3, y, x], 1).unwrap(); // vec4s
        let c2 = b.concat(&[s1, x, s2], 2).unwrap(); // vec4s at destination offsets 0, 8, 20
        let p = b.permute(x, &[1, 0, 2]).unwrap(); // vec4s
        let p2 = b.permute(x, &[2, 0, 1]).unwrap(); // values
        for (name, v) in [("s2", s2), ("c", c), ("c2", c2), ("p", p), ("p2", p2)] {
            b.output(name, v);
        }
    }));
}

/// Concats of whole-vec4 rows as one dispatch per 4 parts (`concat_rows4`): the action stream's
/// [state ; action tokens] (1 + 8 rows of 32), a concat along the last axis of parts of unequal
/// widths over many rows (a row's parts past one 64-lane group), a concat of 6 parts, one of them
/// empty (two dispatches: 4 parts, then the last one after their columns), and one along the
/// first axis (one row). Every variant against the CPU reference, and the dispatch counts where
/// the adapter copies nothing.
#[test]
fn concat_is_one_dispatch_per_four_parts() {
    let case = Case::build("concat in one dispatch", 0.0, WeightStore::new(), |b, ins, rng| {
        let state = rand_input(b, ins, rng, "state", &[1, 1, 32], 1.0);
        let tokens = rand_input(b, ins, rng, "tokens", &[1, 8, 32], 1.0);
        let stream = b.concat(&[state, tokens], 1).unwrap();
        let p: Vec<_> = [4, 300, 8].iter().enumerate().map(|(i, &w)| rand_input(b, ins, rng, &format!("p{i}"), &[3, 70, w], 1.0)).collect();
        let wide = b.concat(&p, 2).unwrap();
        let q: Vec<_> =
            [2, 1, 3, 0, 5, 1].iter().enumerate().map(|(i, &r)| rand_input(b, ins, rng, &format!("q{i}"), &[2, r, 12], 1.0)).collect();
        let six = b.concat(&q, 1).unwrap();
        let y = rand_input(b, ins, rng, "y", &[2, 6, 8], 1.0);
        let z = rand_input(b, ins, rng, "z", &[3, 6, 8], 1.0);
        let batch = b.concat(&[y, z], 0).unwrap();
        for (name, v) in [("stream", stream), ("wide", wide), ("six", six), ("batch", batch)] {
            b.output(name, v);
        }
    });
    case.check();
    let be = cpu_adapter();
    for v in Variants::all_supported(be.gpu.features).into_iter().filter(|v| !v.copies) {
        let e = be.with_variants(v).compile_exec(&case.graph, &case.weights).unwrap();
        assert_eq!((e.stats.dispatches, e.stats.copies), (1 + 1 + 2 + 1, 0), "[{}]", v.describe());
    }
}

/// Copies over collapsed axes (size-1 axes dropped, axes both sides step over as one merged):
/// contiguous blocks (the device's copies where the adapter takes them: one block, or rows whose
/// pitches allow), vec4 copies of rank ≤ 3 with their outer axes on the grid and an innermost run
/// past one 64-lane group, a rank-5 vec4 permute and a value-by-value one.
#[test]
fn copies_over_collapsed_axes() {
    let case = Case::build("copies over collapsed axes", 0.0, WeightStore::new(), |b, ins, rng| {
        let x = rand_input(b, ins, rng, "x", &[3, 40, 320], 1.0);
        let u = rand_input(b, ins, rng, "u", &[3, 40, 300], 1.0);
        let y = rand_input(b, ins, rng, "y", &[2, 64, 128], 1.0);
        let z = rand_input(b, ins, rng, "z", &[3, 5, 7, 304], 1.0);
        let w = rand_input(b, ins, rng, "w", &[2, 3, 4, 5, 8], 1.0);
        let rows = b.slice(x, 2, 64, 256).unwrap(); // 120 rows of 256, pitches of 320 and 256
        let unaligned = b.slice(u, 2, 20, 272).unwrap(); // a pitch of 300: a dispatch
        let whole = b.concat(&[y, y], 0).unwrap(); // one block each
        let grid = b.permute(z, &[1, 0, 2, 3]).unwrap(); // [5, 3, 7·304] in vec4s: 532 a run
        let rank5 = b.permute(w, &[2, 0, 3, 1, 4]).unwrap(); // no axes merge
        let values = b.permute(z, &[0, 1, 3, 2]).unwrap(); // innermost axis moved
        for (name, v) in [("rows", rows), ("unaligned", unaligned), ("whole", whole), ("grid", grid), ("rank5", rank5), ("values", values)]
        {
            b.output(name, v);
        }
    });
    case.check();
    // Where the adapter copies (CPU adapters), the aligned slice is one copy and the concat two;
    // elsewhere the concat's two parts are one dispatch (`concat_rows4`).
    let be = cpu_adapter();
    let copying = Variants::all_supported(be.gpu.features).into_iter().find(|v| v.copies).expect("a CPU adapter copies");
    let n = |v: Variants| {
        let e = be.with_variants(v).compile_exec(&case.graph, &case.weights).unwrap();
        (e.stats.dispatches - e.stats.copies, e.stats.copies)
    };
    assert_eq!(n(copying), (4, 3), "[{}]: the aligned slice and the concat as device copies", copying.describe());
    let plain = Variants { copies: false, ..copying };
    assert_eq!(n(plain), (6, 0), "[{}]: one dispatch per copy, one for the concat", plain.describe());
}

/// A value that no output reads (a chain of a linear, an RMSNorm and a SiLU beside the output's
/// own linear) runs nothing on the device: the same dispatches as the graph without it, and the
/// output still matches the reference.
#[test]
fn values_no_output_reads_run_nothing() {
    let mut ws = WeightStore::new();
    let mut rng = Rng::new(hash("values no output reads"));
    rand_weight(&mut ws, &mut rng, "w.weight", &[48, 32], DType::F32, 0.2);
    rand_weight(&mut ws, &mut rng, "v.weight", &[40, 32], DType::F32, 0.2);
    rand_weight(&mut ws, &mut rng, "norm", &[40], DType::F32, 1.0);
    let build = |dead: bool| {
        Case::build(&format!("values no output reads (dead chain: {dead})"), TOL_F32, ws.clone(), |b, ins, rng| {
            let x = rand_input(b, ins, rng, "x", &[2, 5, 32], 1.0);
            let y = b.linear(x, "w", 48, false).unwrap();
            if dead {
                let v = b.linear(x, "v", 40, false).unwrap();
                let w = b.weight("norm", &[40]).unwrap();
                let n = b.rms_norm(v, Some(w), 40, 1e-6, false).unwrap();
                let _ = b.unary(n, Unary::Silu);
            }
            b.output("y", y);
        })
    };
    let (with, without) = (build(true), build(false));
    with.check();
    let be = cpu_adapter();
    for v in Variants::all_supported(be.gpu.features) {
        let n = |c: &Case| be.with_variants(v).compile_exec(&c.graph, &c.weights).unwrap().stats.dispatches;
        assert_eq!(n(&with), n(&without), "[{}]", v.describe());
    }
}

/// Values of weights and constants alone (`backend::fold`: Qwen3.5's vision position embedding,
/// interpolation constants times a weight table) are computed once at compile: the device runs
/// only what reads an input, and matches the reference.
#[test]
fn constant_subgraphs_fold_at_compile() {
    let mut ws = WeightStore::new();
    let mut rng = Rng::new(hash("constant subgraphs fold"));
    rand_weight(&mut ws, &mut rng, "table", &[1, 48, 96], DType::BF16, 1.0);
    let interp: Vec<f32> = (0..16 * 48).map(|_| rng.normal()).collect();
    let case = Case::build("constant subgraphs fold", TOL_F32, ws, |b, ins, rng| {
        let c = b.constant("interp", &[1, 16, 48], interp.clone()).unwrap();
        let t = b.weight("table", &[1, 48, 96]).unwrap();
        let pe = b.matmul(c, t, false).unwrap(); // [1, 16, 96], from constants alone
        let pe = b.unary(pe, Unary::Silu);
        let x = rand_input(b, ins, rng, "x", &[1, 16, 96], 1.0);
        let y = b.add(x, pe).unwrap();
        b.output("y", y);
    });
    case.check();
    for v in variants() {
        let e = gpu().with_variants(v).compile_exec(&case.graph, &case.weights).unwrap();
        assert_eq!(e.stats.dispatches - e.stats.copies, 1, "[{}]: the matmul and SiLU of constants run at compile", v.describe());
    }
}

#[test]
fn attention_large_logits_need_the_running_max() {
    // Logits of a few hundred (q, k of std 6, d 64: q·k/8 has std ~36): exp
    // overflows f32 unless the kernel subtracts the running max, which random
    // unit inputs never show (an attention without it passed every case above).
    for &(lq, lk, causal) in &[(9, 33, false), (17, 17, true)] {
        let name = format!("attention large logits lq{lq} lk{lk} causal{causal}");
        run(Case::build(&name, TOL_F32, WeightStore::new(), |b, ins, rng| {
            let (h, d) = (2, 64);
            let q = rand_input(b, ins, rng, "q", &[1, lq, h * d], 6.0);
            let k = rand_input(b, ins, rng, "k", &[1, lk, h * d], 6.0);
            let v = rand_input(b, ins, rng, "v", &[1, lk, h * d], 1.0);
            let cfg = AttnCfg {
                n_heads: h,
                n_kv_heads: h,
                head_dim: d,
                scale: 1.0 / (d as f32).sqrt(),
                causal,
                mask: MaskKind::None,
                two_segments: false,
            };
            let y = b.attention(q, k, v, None, None, cfg).unwrap();
            b.output("y", y);
        }));
    }
}

#[test]
fn rms_norm_eps_matters() {
    // Rows of mean square ~1e-6 with eps 1e-6: eps is half the denominator, so
    // a kernel that drops or misplaces it fails (at unit scale it is invisible).
    for &(rows, d, group) in &[(3, 48, 48), (2, 130, 65), (4, 512, 512)] {
        let name = format!("rms_norm tiny rows {rows}x{d} group{group}");
        let mut ws = WeightStore::new();
        let mut rng = Rng::new(hash(&name));
        rand_weight(&mut ws, &mut rng, "w", &[group], DType::F32, 0.5);
        run(Case::build(&name, TOL_F32, ws, |b, ins, rng| {
            let x = rand_input(b, ins, rng, "x", &[rows, d], 1e-3);
            let w = b.weight("w", &[group]).unwrap();
            let y = b.rms_norm(x, Some(w), group, 1e-6, false).unwrap();
            b.output("y", y);
        }));
    }
}
