//! Reference 3-D convolution and space/depth rearrangements over channels-last
//! activations, written as the direct definition (f64 accumulation).

use crate::graph::Conv3dCfg;

/// y[fo, yo, xo, co] = b[co] + r[..] + Σ_{ci, dt, dy, dx} w[co, ci, dt, dy, dx] · x[f, y, x, ci] with
/// f = clamp(fo·st + dt − pad_t, 0, F − 1) (replicated frames), and zero where y or x fall outside.
// The CPU twin takes the operands and shapes as the kernel binds them, one argument each.
#[allow(clippy::too_many_arguments)]
pub fn conv3d(
    x: &[f32],
    xs: &[usize],
    w: &[f32],
    c_out: usize,
    b: Option<&[f32]>,
    r: Option<&[f32]>,
    cfg: &Conv3dCfg,
    out: [usize; 3],
) -> Vec<f32> {
    let (f_in, h_in, w_in, cin) = (xs[0], xs[1], xs[2], xs[3]);
    let [kt, kh, kw] = cfg.kernel;
    let [st, sh, sw] = cfg.stride;
    let [fo_n, ho_n, wo_n] = out;
    let mut y = vec![0f32; fo_n * ho_n * wo_n * c_out];
    let mut acc = vec![0f64; c_out];
    for fo in 0..fo_n {
        for yo in 0..ho_n {
            for xo in 0..wo_n {
                let m = (fo * ho_n + yo) * wo_n + xo;
                for (co, a) in acc.iter_mut().enumerate() {
                    *a = b.map_or(0.0, |b| b[co] as f64);
                }
                for dt in 0..kt {
                    let f = (fo * st + dt) as isize - cfg.pad_t[0] as isize;
                    let f = f.clamp(0, f_in as isize - 1) as usize;
                    for dy in 0..kh {
                        let iy = (yo * sh + dy) as isize - cfg.pad_h[0] as isize;
                        if iy < 0 || iy >= h_in as isize {
                            continue;
                        }
                        for dx in 0..kw {
                            let ix = (xo * sw + dx) as isize - cfg.pad_w[0] as isize;
                            if ix < 0 || ix >= w_in as isize {
                                continue;
                            }
                            let xrow = &x[((f * h_in + iy as usize) * w_in + ix as usize) * cin..][..cin];
                            let tap = (dt * kh + dy) * kw + dx;
                            for (co, a) in acc.iter_mut().enumerate() {
                                let wrow = &w[co * cin * kt * kh * kw..];
                                let mut s = 0f64;
                                for (ci, &xv) in xrow.iter().enumerate() {
                                    s += xv as f64 * wrow[ci * kt * kh * kw + tap] as f64;
                                }
                                *a += s;
                            }
                        }
                    }
                }
                for co in 0..c_out {
                    let rv = r.map_or(0.0, |r| r[m * c_out + co] as f64);
                    y[m * c_out + co] = (acc[co] + rv) as f32;
                }
            }
        }
    }
    y
}

/// See `Op::SpaceToDepth`.
pub fn space_to_depth(x: &[f32], xs: &[usize], stride: [usize; 3], group: usize, pad_t: usize, out: &[usize]) -> Vec<f32> {
    let (h_in, w_in, c) = (xs[1], xs[2], xs[3]);
    let [s0, s1, s2] = stride;
    let (fo_n, ho_n, wo_n, co_n) = (out[0], out[1], out[2], out[3]);
    let mut y = vec![0f32; fo_n * ho_n * wo_n * co_n];
    for fo in 0..fo_n {
        for yo in 0..ho_n {
            for xo in 0..wo_n {
                for j in 0..co_n {
                    let mut s = 0f64;
                    for g in 0..group {
                        let ch = j * group + g;
                        let (ci, rem) = (ch / (s0 * s1 * s2), ch % (s0 * s1 * s2));
                        let (t, h, w) = (rem / (s1 * s2), (rem / s2) % s1, rem % s2);
                        let f = (fo * s0 + t).saturating_sub(pad_t);
                        s += x[((f * h_in + yo * s1 + h) * w_in + xo * s2 + w) * c + ci] as f64;
                    }
                    y[((fo * ho_n + yo) * wo_n + xo) * co_n + j] = (s / group as f64) as f32;
                }
            }
        }
    }
    y
}

/// See `Op::DepthToSpace`.
pub fn depth_to_space(x: &[f32], xs: &[usize], stride: [usize; 3], drop_t: usize, out: &[usize]) -> Vec<f32> {
    let (h_in, w_in, c_in) = (xs[1], xs[2], xs[3]);
    let [s0, s1, s2] = stride;
    let (fo_n, ho_n, wo_n, co_n) = (out[0], out[1], out[2], out[3]);
    let mut y = vec![0f32; fo_n * ho_n * wo_n * co_n];
    for fo in 0..fo_n {
        let (f, t) = ((fo + drop_t) / s0, (fo + drop_t) % s0);
        for yo in 0..ho_n {
            let (iy, h) = (yo / s1, yo % s1);
            for xo in 0..wo_n {
                let (ix, w) = (xo / s2, xo % s2);
                for c in 0..co_n {
                    let ch = ((c * s0 + t) * s1 + h) * s2 + w;
                    y[((fo * ho_n + yo) * wo_n + xo) * co_n + c] = x[((f * h_in + iy) * w_in + ix) * c_in + ch];
                }
            }
        }
    }
    y
}
