//! The CPU-adapter kernels that use subgroups (`Tiling::Cpu` with subgroups on,
//! what `Variants::choose` picks on lavapipe). `Variants::all_supported` lists
//! the Cpu tiling only without subgroups, so these cases run that variant
//! explicitly: K blocks of 32 with tails, K % 4 != 0 (fallback kernel), rows
//! and columns that are not multiples of the register block, single rows, and
//! an M for every row block of `shaders/linear_cpu_sg.wgsl` (checked).

use crate::harness::*;
use sgwam::backend::cpu::CpuBackend;
use sgwam::backend::wgpu::kernels::linear::{cpu_sg_entries, cpu_sg_entry};
use sgwam::backend::wgpu::{Tiling, Variants};
use sgwam::backend::{Backend, Executable};
use sgwam::tensor::{compare, DType, Rng};
use sgwam::weights::WeightStore;

fn check_cpu_sg(case: &Case) {
    if !gpu().gpu.features.contains(wgpu::Features::SUBGROUP) {
        eprintln!("{}: no subgroups on this adapter, the sg path cannot be selected", case.name);
        return;
    }
    let want = CpuBackend.compile(&case.graph, &case.weights).and_then(|mut e| e.run(&case.inputs)).unwrap();
    for f16 in [false, true] {
        let v = Variants { tiling: Tiling::Cpu, subgroups: true, f16 };
        let mut exec = gpu().with_variants(v).compile_exec(&case.graph, &case.weights).unwrap();
        exec.poison();
        let got = exec.run(&case.inputs).unwrap();
        for (k, w) in &want {
            let s = compare(got[k].f32().unwrap(), w.f32().unwrap());
            assert!(
                !s.non_finite && s.max_rel <= case.tol,
                "{} [{}] {k}: max rel {:.3e} > {:.1e}",
                case.name,
                v.describe(),
                s.max_rel,
                case.tol
            );
        }
    }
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
    for dt in [DType::F32, DType::F16] {
        let hit: std::collections::BTreeSet<&str> = shapes.iter().map(|s| cpu_sg_entry(dt, s.0)).collect();
        for e in cpu_sg_entries(dt) {
            assert!(hit.contains(e), "no conformance shape selects {e} ({} weights): add an M for it", dt.name());
        }
    }
    for &(m, k, n) in &shapes {
        for dt in [DType::F32, DType::F16, DType::BF16] {
            for (bias, res) in [(false, false), (true, true)] {
                let name = format!("linear cpu-sg m{m} k{k} n{n} {} bias{bias} res{res}", dt.name());
                let mut ws = WeightStore::new();
                let mut rng = Rng::new(hash(&name) ^ 11);
                rand_weight(&mut ws, &mut rng, "l.weight", &[n, k], dt, 1.0 / (k as f32).sqrt());
                rand_weight(&mut ws, &mut rng, "l.bias", &[n], DType::F32, 0.5);
                let tol = if dt == DType::F32 { TOL_F32 } else { TOL_16 };
                let case = Case::build(&name, tol, ws, |b, ins, rng| {
                    let x = rand_input(b, ins, rng, "x", &[m, k], 1.0);
                    let r = if res { Some(rand_input(b, ins, rng, "r", &[m, n], 1.0)) } else { None };
                    let y = b.linear_res(x, "l", n, bias, r).unwrap();
                    b.output("y", y);
                });
                check_cpu_sg(&case);
            }
        }
    }
}

#[test]
fn linear_cpu_sg_shader_matches_its_generator() {
    // shaders/linear_cpu_sg.wgsl is generated; an edit by hand (or a generator
    // change without regenerating) fails here.
    let root = env!("CARGO_MANIFEST_DIR");
    match std::process::Command::new("python3").arg("weights_tool/gen_linear_cpu_sg.py").arg("--check").current_dir(root).output() {
        Ok(o) => assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr)),
        Err(e) => eprintln!("python3 not runnable ({e}): cannot check shaders/linear_cpu_sg.wgsl against its generator"),
    }
}
