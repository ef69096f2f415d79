//! Reference linear and batched matmul, accumulating in f64.

/// y[m, n] = Σ_k x[m, k]·w[n, k] (+ b[n]) (+ r[m, n]).
pub fn linear(x: &[f32], w: &[f32], b: Option<&[f32]>, r: Option<&[f32]>, m: usize, k: usize, n: usize) -> Vec<f32> {
    let mut y = vec![0f32; m * n];
    for i in 0..m {
        let xr = &x[i * k..(i + 1) * k];
        for j in 0..n {
            let wr = &w[j * k..(j + 1) * k];
            let mut acc = 0f64;
            for t in 0..k {
                acc += xr[t] as f64 * wr[t] as f64;
            }
            if let Some(b) = b {
                acc += b[j] as f64;
            }
            if let Some(r) = r {
                acc += r[i * n + j] as f64;
            }
            y[i * n + j] = acc as f32;
        }
    }
    y
}

/// c[b] = a[b] [M, K] × (b[b] [K, N], or [N, K] when `trans_b`).
pub fn matmul(a: &[f32], bm: &[f32], batch: usize, m: usize, k: usize, n: usize, trans_b: bool) -> Vec<f32> {
    let mut c = vec![0f32; batch * m * n];
    for bi in 0..batch {
        let (a, bm) = (&a[bi * m * k..], &bm[bi * k * n..]);
        for i in 0..m {
            for j in 0..n {
                let mut acc = 0f64;
                for t in 0..k {
                    let bv = if trans_b { bm[j * k + t] } else { bm[t * n + j] };
                    acc += a[i * k + t] as f64 * bv as f64;
                }
                c[bi * m * n + i * n + j] = acc as f32;
            }
        }
    }
    c
}
