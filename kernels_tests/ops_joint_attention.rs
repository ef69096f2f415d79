//! Joint attention as SG-WAM runs it: video queries attend the keys of their own view
//! (ordinary attention, batch = views), action queries attend [all video keys ; action keys]
//! through the attention op's second key segment, with no concatenated copy. Checked against
//! the definition, written out with existing ops: concatenate every token, one Full mask
//! (block-diagonal per view for video rows, all-visible for action rows), softmax, split.

use crate::harness::*;
use sgwam::backend::cpu::CpuBackend;
use sgwam::backend::{Backend, Executable};
use sgwam::graph::*;
use sgwam::model::ltx::transformer::attn_cfg;
use sgwam::tensor::compare;
use sgwam::weights::WeightStore;

/// Far below any score, so masked keys get exactly zero weight in f32 and f64.
const BLOCKED: f32 = -1e9;

fn joint_case(views: usize, n: usize, na: usize, h: usize, hd: usize) {
    let d = h * hd;
    let name = format!("joint attention views{views} n{n} actions{na} h{h} d{hd}");
    let vn = views * n;
    let case = Case::build(&name, TOL_F32, WeightStore::new(), |b, ins, rng| {
        let qv = rand_input(b, ins, rng, "qv", &[views, n, d], 1.0);
        let kv = rand_input(b, ins, rng, "kv", &[views, n, d], 1.0);
        let vv = rand_input(b, ins, rng, "vv", &[views, n, d], 1.0);
        let qa = rand_input(b, ins, rng, "qa", &[1, na, d], 1.0);
        let ka = rand_input(b, ins, rng, "ka", &[1, na, d], 1.0);
        let va = rand_input(b, ins, rng, "va", &[1, na, d], 1.0);
        // Kernel path.
        let video = b.attention(qv, kv, vv, None, None, attn_cfg(h, hd, MaskKind::None, false)).unwrap();
        let kf = b.reshape(kv, &[1, vn, d]).unwrap();
        let vf = b.reshape(vv, &[1, vn, d]).unwrap();
        let action = b.attention(qa, kf, vf, Some((ka, va)), None, attn_cfg(h, hd, MaskKind::None, true)).unwrap();
        b.output("video", video);
        b.output("action", action);
        // The definition: concatenate, mask, softmax, split.
        let qf = b.reshape(qv, &[1, vn, d]).unwrap();
        let q_all = b.concat(&[qf, qa], 1).unwrap();
        let k_all = b.concat(&[kf, ka], 1).unwrap();
        let v_all = b.concat(&[vf, va], 1).unwrap();
        let lt = vn + na;
        let mut mask = vec![0f32; lt * lt];
        for i in 0..vn {
            for j in 0..lt {
                let same_view = j < vn && j / n == i / n;
                if !same_view {
                    mask[i * lt + j] = BLOCKED;
                }
            }
        }
        let m = b.constant("joint_mask", &[1, lt, lt], mask).unwrap();
        let all = b.attention(q_all, k_all, v_all, None, Some(m), attn_cfg(h, hd, MaskKind::Full, false)).unwrap();
        let rv = b.slice(all, 1, 0, vn).unwrap();
        let rv = b.reshape(rv, &[views, n, d]).unwrap();
        let ra = b.slice(all, 1, vn, na).unwrap();
        b.output("ref_video", rv);
        b.output("ref_action", ra);
    });
    // CPU: kernel path vs definition.
    let want = CpuBackend.compile(&case.graph, &case.weights).unwrap().run(&case.inputs).unwrap();
    for (got, reference) in [("video", "ref_video"), ("action", "ref_action")] {
        let s = compare(want[got].f32().unwrap(), want[reference].f32().unwrap());
        assert!(s.max_rel <= 1e-6, "{name} [cpu] {got} vs {reference}: {:.3e}", s.max_rel);
    }
    // Every device variant (NaN-poisoned activations): kernel path vs the CPU definition.
    for v in variants() {
        let mut ex = gpu().with_variants(v).compile_exec(&case.graph, &case.weights).unwrap();
        ex.poison();
        let got = ex.run(&case.inputs).unwrap();
        for (o, reference) in [("video", "ref_video"), ("action", "ref_action"), ("ref_action", "ref_action")] {
            let s = compare(got[o].f32().unwrap(), want[reference].f32().unwrap());
            assert!(!s.non_finite && s.max_rel <= case.tol, "{name} [{}] {o} vs cpu {reference}: {:.3e}", v.describe(), s.max_rel);
        }
    }
    // And the harness' own all-outputs comparison.
    let r = case.check();
    eprintln!("{name}: {r:?}");
}

#[test]
fn joint_attention_matches_concat_mask_softmax_split() {
    joint_case(1, 7, 9, 4, 16);
    joint_case(2, 15, 37, 2, 64);
    joint_case(3, 1, 1, 1, 8);
    joint_case(2, 33, 5, 3, 32);
}

/// Action tokens alone (no video key visible to them would be a bug): the second segment is
/// not silently dropped — removing it changes the output.
#[test]
fn joint_attention_second_segment_matters() {
    let case = Case::build("joint second segment", TOL_F32, WeightStore::new(), |b, ins, rng| {
        let qa = rand_input(b, ins, rng, "qa", &[1, 5, 32], 1.0);
        let kv = rand_input(b, ins, rng, "kv", &[1, 11, 32], 1.0);
        let vv = rand_input(b, ins, rng, "vv", &[1, 11, 32], 1.0);
        let ka = rand_input(b, ins, rng, "ka", &[1, 5, 32], 1.0);
        let va = rand_input(b, ins, rng, "va", &[1, 5, 32], 1.0);
        let j = b.attention(qa, kv, vv, Some((ka, va)), None, attn_cfg(2, 16, MaskKind::None, true)).unwrap();
        let o = b.attention(qa, kv, vv, None, None, attn_cfg(2, 16, MaskKind::None, false)).unwrap();
        b.output("joint", j);
        b.output("video_only", o);
    });
    let out = CpuBackend.compile(&case.graph, &case.weights).unwrap().run(&case.inputs).unwrap();
    assert!(compare(out["joint"].f32().unwrap(), out["video_only"].f32().unwrap()).max_rel > 1e-2);
    case.check();
}
