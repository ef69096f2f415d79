//! Reference data movement: gather, permute, slice, concat.

use crate::graph::builder::contiguous_strides;

pub fn gather(table: &[f32], d: usize, ids: &[i32]) -> Vec<f32> {
    let mut y = Vec::with_capacity(ids.len() * d);
    for &i in ids {
        y.extend_from_slice(&table[i as usize * d..][..d]);
    }
    y
}

pub fn permute(x: &[f32], shape: &[usize], perm: &[usize]) -> Vec<f32> {
    let st = contiguous_strides(shape);
    let out: Vec<usize> = perm.iter().map(|&p| shape[p]).collect();
    let n: usize = out.iter().product();
    let mut y = vec![0f32; n];
    let mut idx = vec![0usize; out.len()];
    for (i, o) in y.iter_mut().enumerate() {
        let mut rem = i;
        for d in (0..out.len()).rev() {
            idx[d] = rem % out[d];
            rem /= out[d];
        }
        let src: usize = idx.iter().zip(perm).map(|(&ix, &p)| ix * st[p]).sum();
        *o = x[src];
    }
    y
}

pub fn slice(x: &[f32], shape: &[usize], axis: usize, start: usize, len: usize) -> Vec<f32> {
    let outer: usize = shape[..axis].iter().product();
    let inner: usize = shape[axis + 1..].iter().product();
    let mut y = Vec::with_capacity(outer * len * inner);
    for o in 0..outer {
        let base = (o * shape[axis] + start) * inner;
        y.extend_from_slice(&x[base..base + len * inner]);
    }
    y
}

pub fn concat(parts: &[(&[f32], &[usize])], axis: usize) -> Vec<f32> {
    let shape0 = parts[0].1;
    let outer: usize = shape0[..axis].iter().product();
    let inner: usize = shape0[axis + 1..].iter().product();
    let mut y = vec![];
    for o in 0..outer {
        for (x, s) in parts {
            let chunk = s[axis] * inner;
            y.extend_from_slice(&x[o * chunk..(o + 1) * chunk]);
        }
    }
    y
}
