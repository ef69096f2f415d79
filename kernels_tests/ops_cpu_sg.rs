//! The CPU-adapter kernels that use subgroups (`Tiling::Cpu` with subgroups on,
//! what `Variants::choose` picks on lavapipe). `Variants::all_supported` lists
//! the Cpu tiling only without subgroups, so these cases run that variant
//! explicitly: K blocks of 32 with tails, K % 4 != 0 (fallback kernel), rows
//! and columns that are not multiples of the register block, single rows, and
//! an M for every row block of `shaders/linear_cpu_sg.wgsl` (checked). The
//! same for the texture form (`shaders/linear_cpu_tex.wgsl`, lavapipe's
//! default), plus shared x packs and a weight split over two textures.

use crate::harness::*;
use sgwam::backend::cpu::CpuBackend;
use sgwam::backend::wgpu::kernels::linear::{cpu_entries, cpu_entry, reads_x_buffer};
use sgwam::backend::wgpu::{Tiling, Variants};
use sgwam::backend::{Backend, Executable};
use sgwam::tensor::{DType, Rng};
use sgwam::weights::WeightStore;

fn check_cpu_sg(case: &Case) {
    // Their broadcast path runs at subgroups of 8; at other sizes (16 with 512-bit vectors) this
    // checks the plain path they take there.
    let g = cpu_adapter();
    assert!(
        g.gpu.features.contains(wgpu::Features::SUBGROUP),
        "{}: the CPU adapter {} has no subgroups, which the sg linears need",
        case.name,
        g.gpu.adapter.name
    );
    for f16 in [false, true] {
        check_variant(
            case,
            Variants { tiling: Tiling::Cpu, subgroups: true, f16, textures: false, copies: false, flash: true, linear_fusions: true },
            None,
        );
    }
}

/// Runs `case` on variant `v` against the CPU reference; with `dispatches`,
/// also checks the plan's dispatch count (which tells the texture path was taken).
fn check_variant(case: &Case, v: Variants, dispatches: Option<usize>) {
    let want = CpuBackend.compile(&case.graph, &case.weights).and_then(|mut e| e.run(&case.inputs)).unwrap();
    let mut exec = cpu_adapter().with_variants(v).compile_exec(&case.graph, &case.weights).unwrap();
    if let Some(d) = dispatches {
        assert_eq!(exec.stats.dispatches, d, "{}: dispatches (pack + linears) on the texture variant", case.name);
    }
    exec.poison();
    let got = exec.run(&case.inputs).unwrap();
    assert_outputs(case, &v.describe(), &got, &want);
}

#[test]
fn linear_cpu_subgroup_variant() {
    // (m, k, n): K = 32·b, 32·b + 4·t, < 32, odd; M and N off the row blocks
    // (1, 4, 16, 32 rows) and the 4/8 columns; M picks the row block, and
    // every block of the file must be picked by some M below.
    let shapes = [
        (1, 64, 1),
        (1, 32, 8),
        (3, 96, 5),
        (17, 36, 33),
        (16, 128, 64),
        (37, 160, 130),
        (9, 100, 7),
        (5, 33, 12),
        (2, 4, 3),
        (60, 68, 20),
        (130, 40, 9),
    ];
    for case in linear_cases(false, &shapes) {
        check_cpu_sg(&case);
    }
}

/// Every dtype, with and without bias + residual, for each (m, k, n); first
/// checks that some m selects every row block of the buffer (or texture) file.
fn linear_cases(textures: bool, shapes: &[(usize, usize, usize)]) -> Vec<Case> {
    // The texture kernels' costs (so their choices) follow the adapter's subgroup size.
    let lanes = cpu_adapter().gpu.adapter.broadcast_lanes().unwrap_or(8);
    for dt in [DType::F32, DType::F16] {
        let hit: std::collections::BTreeSet<&str> = shapes.iter().map(|s| cpu_entry(textures, lanes, dt, s.0, s.1, s.2)).collect();
        for e in cpu_entries(textures, lanes, dt) {
            assert!(hit.contains(e), "no conformance shape selects {e} ({} weights): add an M for it", dt.name());
        }
    }
    let mut cases = vec![];
    for &(m, k, n) in shapes {
        for dt in [DType::F32, DType::F16, DType::BF16] {
            for (bias, res) in [(false, false), (true, true)] {
                let tag = if textures { "cpu-tex" } else { "cpu-sg" };
                let name = format!("linear {tag} m{m} k{k} n{n} {} bias{bias} res{res}", dt.name());
                let mut ws = WeightStore::new();
                let mut rng = Rng::new(hash(&name) ^ 11);
                rand_weight(&mut ws, &mut rng, "l.weight", &[n, k], dt, 1.0 / (k as f32).sqrt());
                rand_weight(&mut ws, &mut rng, "l.bias", &[n], DType::F32, 0.5);
                let tol = if dt == DType::F32 { TOL_F32 } else { TOL_16 };
                cases.push(Case::build(&name, tol, ws, |b, ins, rng| {
                    let x = rand_input(b, ins, rng, "x", &[m, k], 1.0);
                    let r = if res { Some(rand_input(b, ins, rng, "r", &[m, n], 1.0)) } else { None };
                    let y = b.linear_res(x, "l", n, bias, r).unwrap();
                    b.output("y", y);
                }));
            }
        }
    }
    cases
}

#[test]
fn generated_shaders_match_their_generators() {
    // The CPU-adapter linears, delta rule and attention (shaders/gen/) are generated; an edit by
    // hand (or a generator change without regenerating) fails here.
    let root = env!("CARGO_MANIFEST_DIR");
    for script in ["shaders/gen/linear_cpu.py", "shaders/gen/deltanet_cpu.py", "shaders/gen/attention_cpu.py"] {
        match std::process::Command::new("python3").arg(script).arg("--check").current_dir(root).output() {
            Ok(o) => assert!(o.status.success(), "{script}: {}", String::from_utf8_lossy(&o.stderr)),
            Err(e) => panic!("python3 not runnable ({e}): cannot check {script}'s shaders against it; install python3"),
        }
    }
}

#[test]
fn linear_cpu_texture_variant() {
    // The texture linears (lavapipe's default): x packed into a texture, weights
    // as textures. (m, k, n): K % 32 != 0 and K % 4 != 0 (both textures are
    // zero-padded), N across several 64-lane column groups and off the 4/8
    // columns, M off the row blocks; every block must be picked by some M.
    assert_texture_linears_here();
    // Small x is read from its buffer (no pack: 1 dispatch), the rest packed or copied (2); all
    // occur, with K % 4 == 0 on each (K % 4 != 0 always packs).
    // The blocks are chosen by work per row as well as by M: the small blocks launch faster, so
    // 16-bit weights take 2 rows at (6, 400, 260), 8 at (13, 500, 520), 12 at (35, 500, 400) and
    // 16 at (64, 1024, 512), 15 (where 12 and 16 pad) at (90, 512, 512), and f32 16 at
    // (64, 500, 512) and 24 at (72, 500, 512).
    let shapes = [
        (16, 64, 1),
        (17, 36, 33),
        (37, 160, 300),
        (60, 66, 20),
        (130, 40, 9),
        (24, 33, 12),
        (48, 100, 517),
        (20, 5, 70),
        (96, 128, 200),
        (6, 400, 260),
        (13, 500, 520),
        (35, 500, 400),
        (64, 500, 512),
        (72, 500, 512),
        (64, 1024, 512),
        (90, 512, 512),
        // At 16 lanes (other costs): f32 R = 1 needs one long row (R = 4 launches as fast), 16-bit
        // R = 2 two long rows (R = 4 launches faster).
        (1, 256, 256),
        (2, 512, 512),
    ];
    let packs = |&(m, k, n): &(usize, usize, usize)| usize::from(!reads_x_buffer(m, k, n));
    assert!(shapes.iter().any(|s| packs(s) == 0), "no shape reads x from its buffer");
    assert!(shapes.iter().any(|s| packs(s) == 1 && s.1 % 4 == 0 && s.1 % 64 != 0), "no shape with K % 4 == 0 packs x");
    // Rows of K % 64 == 0 values go into the texture by a device copy instead (one command too).
    assert!(shapes.iter().any(|s| packs(s) == 1 && s.1 % 64 == 0), "no shape copies x into its texture");
    for (case, shape) in linear_cases(true, &shapes).iter().zip(shapes.iter().flat_map(|s| [s; 6])) {
        check_tex(case, 1 + packs(shape));
    }
}

#[test]
fn linear_cpu_texture_shares_packs_and_splits_tall_weights() {
    // q/k/v-style: three linears on one x pack it once (4 dispatches), and a
    // fourth on another value repacks (x large enough to be packed); a weight
    // taller than one texture (N / 4 texel rows over the device's texture height) is split.
    assert_texture_linears_here();
    let (m, k) = (300, 140);
    let (nq, nk, nv, no) = (56, 52, 52, 48);
    for (kin, n) in [(k, nq), (k, nk), (k, nv), (nq + nk + nv, no)] {
        assert!(!reads_x_buffer(m, kin, n), "{m} x {kin} -> {n} would read x from its buffer: no pack to share");
    }
    let mut ws = WeightStore::new();
    let mut rng = Rng::new(5);
    for (name, n, kin) in [("q", nq, k), ("k", nk, k), ("v", nv, k), ("o", no, nq + nk + nv)] {
        rand_weight(&mut ws, &mut rng, &format!("{name}.weight"), &[n, kin], DType::F32, 0.2);
    }
    let case = Case::build("linear cpu-tex shared pack", TOL_F32, ws, |b, ins, rng| {
        let x = rand_input(b, ins, rng, "x", &[m, k], 1.0);
        let q = b.linear(x, "q", nq, false).unwrap();
        let kk = b.linear(x, "k", nk, false).unwrap();
        let v = b.linear(x, "v", nv, false).unwrap();
        let qkv = b.concat(&[q, kk, v], 1).unwrap();
        let o = b.linear(qkv, "o", no, false).unwrap();
        b.output("o", o);
    });
    // 4 linears + 2 packs + the concat: its three parts (300 rows of 52–56 values each, enough to
    // copy) as the device's copies here, one dispatch without them.
    let plain =
        Variants { tiling: Tiling::Cpu, subgroups: true, f16: true, textures: false, copies: false, flash: true, linear_fusions: true };
    assert_eq!(cpu_adapter().with_variants(plain).compile_exec(&case.graph, &case.weights).unwrap().stats.dispatches, 4 + 1);
    check_tex(&case, 6 + 3);
    // Both x values ([300, 140] and [300, 160]) pack into one texture of 40 × 336 texels at
    // subgroups of 8, 48 × 336 at 16 (K to multiples of 4 · lanes, / 4; M to TEX_ROW_PAD),
    // counted with the activations.
    let lanes = cpu_adapter().gpu.adapter.broadcast_lanes().unwrap() as usize;
    let k4p = 160u64.next_multiple_of(4 * lanes as u64) / 4;
    let peak = |textures| {
        let v = Variants { tiling: Tiling::Cpu, subgroups: true, f16: true, textures, copies: textures, flash: true, linear_fusions: true };
        cpu_adapter().with_variants(v).compile_exec(&case.graph, &case.weights).unwrap().stats.peak_activation_bytes
    };
    assert_eq!(peak(true) - peak(false), k4p * 336 * 16, "x texture bytes in the plan's peak");

    let max_dim = cpu_adapter().gpu.limits.max_texture_dimension_2d as usize;
    let n = 4 * max_dim + 37;
    let mut ws = WeightStore::new();
    rand_weight(&mut ws, &mut rng, "tall.weight", &[n, 8], DType::F32, 0.3);
    let case = Case::build("linear cpu-tex tall weight", TOL_F32, ws, |b, ins, rng| {
        let x = rand_input(b, ins, rng, "x", &[16, 8], 1.0);
        let y = b.linear(x, "tall", n, false).unwrap();
        b.output("y", y);
    });
    check_tex(&case, 3);
}

/// Whether this adapter can take the texture linears (else the tests say so and skip).
/// The texture linears run on the CPU adapter; one without what they need fails the case.
fn assert_texture_linears_here() {
    let g = cpu_adapter();
    assert!(
        g.gpu.features.contains(wgpu::Features::SUBGROUP) && g.gpu.adapter.supports_texture_linears(),
        "the texture linears need subgroups of 8 or 16 and read-only rgba32 storage textures: the CPU adapter {} lacks them",
        g.gpu.adapter.name
    );
}

/// `case` on the texture variant, taking `dispatches` dispatches.
fn check_tex(case: &Case, dispatches: usize) {
    check_variant(
        case,
        Variants { tiling: Tiling::Cpu, subgroups: true, f16: true, textures: true, copies: true, flash: true, linear_fusions: true },
        Some(dispatches),
    );
}
