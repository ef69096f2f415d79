//! M-RoPE position ids (T, H, W) of a token sequence, exactly as upstream's
//! `Qwen3_5Model.get_rope_index`, and the host-built cos/sin tables of the text
//! decoder and of the vision tower.

use crate::bail;
use crate::error::Result;

use super::config::{TextConfig, VisionConfig};

/// Token types of `mm_token_type_ids`: text 0, image 1, video 2.
pub const TEXT: i32 = 0;
pub const IMAGE: i32 = 1;
pub const VIDEO: i32 = 2;

/// `mm_token_type_ids` from ids, as the upstream processor builds it.
pub fn token_types(input_ids: &[i32], image_token_id: i32, video_token_id: i32) -> Vec<i32> {
    input_ids
        .iter()
        .map(|&t| {
            if t == image_token_id {
                IMAGE
            } else if t == video_token_id {
                VIDEO
            } else {
                TEXT
            }
        })
        .collect()
}

/// Positions of one sequence: three rows (T, H, W) of length L.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Positions {
    pub t: Vec<i64>,
    pub h: Vec<i64>,
    pub w: Vec<i64>,
}

impl Positions {
    /// Plain text of `len` tokens: all rows 0 … len−1.
    pub fn text(len: usize) -> Self {
        let r: Vec<i64> = (0..len as i64).collect();
        Positions { t: r.clone(), h: r.clone(), w: r }
    }

    pub fn len(&self) -> usize {
        self.t.len()
    }
    pub fn is_empty(&self) -> bool {
        self.t.is_empty()
    }

    /// The position a following text token takes: max over all rows + 1 (0 when empty).
    pub fn next(&self) -> i64 {
        self.t.iter().chain(&self.h).chain(&self.w).copied().max().map_or(0, |m| m + 1)
    }

    /// Appends `n` text tokens continuing sequentially (the planner's query tokens).
    pub fn extend_text(&mut self, n: usize) {
        let s = self.next();
        for i in 0..n as i64 {
            self.t.push(s + i);
            self.h.push(s + i);
            self.w.push(s + i);
        }
    }

    /// Upstream `get_rope_index` for one sequence: maximal runs of equal token type;
    /// a text run of n advances all rows together; an image (type 1) or video (type 2)
    /// run takes the next grid (t, gh, gw) of its kind (video grids are first split
    /// into t single-frame grids, as upstream does) and gives merged token (f, r, c)
    /// T = cur + f, H = cur + r, W = cur + c; then cur = max + 1.
    pub fn from_token_types(types: &[i32], image_grids: &[[usize; 3]], video_grids: &[[usize; 3]], merge: usize) -> Result<Self> {
        let videos: Vec<[usize; 3]> = video_grids.iter().flat_map(|g| std::iter::repeat_n([1, g[1], g[2]], g[0])).collect();
        let (mut next_image, mut next_video) = (0usize, 0usize);
        let mut p = Positions { t: vec![], h: vec![], w: vec![] };
        let mut cur: i64 = 0;
        let mut i = 0;
        while i < types.len() {
            let kind = types[i];
            let mut j = i;
            while j < types.len() && types[j] == kind {
                j += 1;
            }
            let n = j - i;
            match kind {
                TEXT => {
                    for k in 0..n as i64 {
                        p.t.push(cur + k);
                        p.h.push(cur + k);
                        p.w.push(cur + k);
                    }
                    cur += n as i64;
                }
                IMAGE | VIDEO => {
                    let (list, idx, what) =
                        if kind == IMAGE { (image_grids, &mut next_image, "image") } else { (&videos[..], &mut next_video, "video frame") };
                    let Some(&[gt, gh, gw]) = list.get(*idx) else {
                        bail!(Input, "token run at {i}..{j} is the {}th {what} but only {} grids were given", *idx + 1, list.len())
                    };
                    *idx += 1;
                    if merge == 0 || gh % merge != 0 || gw % merge != 0 {
                        bail!(Input, "{what} grid {:?} is not divisible by the merge size {merge}", [gt, gh, gw]);
                    }
                    let (hh, ww) = (gh / merge, gw / merge);
                    if gt * hh * ww != n {
                        bail!(Input, "{what} grid {:?} needs {} pad tokens, the run at {i}..{j} has {n}", [gt, gh, gw], gt * hh * ww);
                    }
                    let mut mx = cur;
                    for f in 0..gt as i64 {
                        for r in 0..hh as i64 {
                            for c in 0..ww as i64 {
                                let (a, b, d) = (cur + f, cur + r, cur + c);
                                p.t.push(a);
                                p.h.push(b);
                                p.w.push(d);
                                mx = mx.max(a).max(b).max(d);
                            }
                        }
                    }
                    cur = mx + 1;
                }
                other => bail!(Input, "mm_token_type_ids[{i}] = {other}; expected 0 (text), 1 (image) or 2 (video)"),
            }
            i = j;
        }
        if next_image != image_grids.len() {
            bail!(Input, "{} image grids given but the tokens hold {next_image} image runs", image_grids.len());
        }
        if next_video != videos.len() {
            bail!(Input, "{} video frames given but the tokens hold {next_video} video runs", videos.len());
        }
        Ok(p)
    }
}

/// `1 / θ^(2i/dim)` for i < dim/2, in f32 as torch computes it.
fn inv_freq(theta: f64, dim: usize) -> Vec<f32> {
    (0..dim / 2).map(|i| 1.0f32 / (theta as f32).powf((2 * i) as f32 / dim as f32)).collect()
}

/// (cos, sin) of `angle` (an f32 product, as torch forms it), rounded to f32.
fn cos_sin(angle: f32) -> (f32, f32) {
    let a = angle as f64;
    (a.cos() as f32, a.sin() as f32)
}

/// The decoder's interleaved M-RoPE tables, each [L, rd/2]: frequency j takes its
/// position from H when j ≡ 1 (mod 3) and j < 3·section[1], from W when j ≡ 2 (mod 3)
/// and j < 3·section[2], from T otherwise (upstream `recomposition_frequencies`).
pub fn text_rope_tables(cfg: &TextConfig, pos: &Positions) -> (Vec<f32>, Vec<f32>) {
    let rd = cfg.rotary_dim();
    let inv = inv_freq(cfg.rope_theta, rd);
    let half = rd / 2;
    let sec = &cfg.mrope_section;
    let (mut cos, mut sin) = (Vec::with_capacity(pos.len() * half), Vec::with_capacity(pos.len() * half));
    for l in 0..pos.len() {
        for (j, &f) in inv.iter().enumerate() {
            let p = if j % 3 == 1 && j < 3 * sec[1] {
                pos.h[l]
            } else if j % 3 == 2 && j < 3 * sec[2] {
                pos.w[l]
            } else {
                pos.t[l]
            };
            let (c, s) = cos_sin(p as f32 * f);
            cos.push(c);
            sin.push(s);
        }
    }
    (cos, sin)
}

/// Full-resolution (row, col) of every patch row of `pixel_values`: per grid
/// (t, gh, gw), t frames of gh·gw patches in merge-block-major order.
pub fn patch_coords(grids: &[[usize; 3]], merge: usize) -> Vec<(usize, usize, usize, usize)> {
    // (row, col, gh, gw)
    let mut out = vec![];
    for &[t, gh, gw] in grids {
        for _ in 0..t {
            for br in 0..gh / merge {
                for bc in 0..gw / merge {
                    for ir in 0..merge {
                        for ic in 0..merge {
                            out.push((br * merge + ir, bc * merge + ic, gh, gw));
                        }
                    }
                }
            }
        }
    }
    out
}

/// The vision tower's 2-D rotary tables, each [N, hd/2]: angles
/// `[row·inv[0..hd/4) | col·inv[0..hd/4)]` with `inv` over hd/2 (θ = rope_theta).
pub fn vision_rope_tables(cfg: &VisionConfig, grids: &[[usize; 3]]) -> (Vec<f32>, Vec<f32>) {
    let hd = cfg.head_dim();
    let inv = inv_freq(cfg.rope_theta, hd / 2);
    let coords = patch_coords(grids, cfg.spatial_merge_size);
    let (mut cos, mut sin) = (Vec::with_capacity(coords.len() * hd / 2), Vec::with_capacity(coords.len() * hd / 2));
    for &(r, c, _, _) in &coords {
        for axis in [r, c] {
            for &f in &inv {
                let (co, si) = cos_sin(axis as f32 * f);
                cos.push(co);
                sin.push(si);
            }
        }
    }
    (cos, sin)
}

/// Bilinear (align_corners) taps along one axis of the learned grid: index `i` of a
/// grid of `size` maps to `src = f32(i·(side−1)) / f32(max(size−1, 1))`; taps
/// floor(src) and floor(src)+1 (clamped), weights `1 − |src − tap|` (upstream
/// `_interpolation_axis_taps_weights`, f32).
pub fn interp_taps(i: usize, size: usize, side: usize) -> [(usize, f32); 2] {
    let src = (i as f32 * (side - 1) as f32) / (size.saturating_sub(1).max(1)) as f32;
    let fl = src.floor();
    let t0 = fl as usize;
    let w0 = 1.0 - (src - fl).abs();
    let w1 = (1.0 - (src - fl - 1.0).abs()).max(0.0);
    [(t0.min(side - 1), w0.max(0.0)), ((t0 + 1).min(side - 1), w1)]
}

/// The [size, side] interpolation matrix of one axis (rows: target index).
pub fn interp_matrix(size: usize, side: usize) -> Vec<f32> {
    let mut m = vec![0f32; size * side];
    for i in 0..size {
        for (t, w) in interp_taps(i, size, side) {
            m[i * side + t] += w;
        }
    }
    m
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::golden::Golden;
    use std::path::Path;

    fn case(name: &str) -> (Golden, super::super::config::Qwen35Config) {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("kernels_tests/golden/qwen3_5").join(name);
        (Golden::open(&dir.join("golden.safetensors")).unwrap(), super::super::config::Qwen35Config::load(&dir).unwrap())
    }

    #[test]
    fn positions_match_golden_position_ids() {
        for name in ["tiny_f32", "tiny_bf16_two_images", "tiny_vheads"] {
            let (g, cfg) = case(name);
            let (_, ids) = g.ints("input_ids").unwrap();
            let ids: Vec<i32> = ids.iter().map(|&x| x as i32).collect();
            let (_, mm) = g.ints("mm_token_type_ids").unwrap();
            let mm: Vec<i32> = mm.iter().map(|&x| x as i32).collect();
            assert_eq!(mm, token_types(&ids, cfg.image_token_id, cfg.video_token_id), "{name}: mm_token_type_ids");
            let (_, gr) = g.ints("image_grid_thw").unwrap();
            let grids: Vec<[usize; 3]> = gr.chunks(3).map(|c| [c[0] as usize, c[1] as usize, c[2] as usize]).collect();
            let p = Positions::from_token_types(&mm, &grids, &[], cfg.vision.spatial_merge_size).unwrap();
            let (shape, want) = g.ints("position_ids").unwrap();
            assert_eq!(shape, vec![3, 1, ids.len()]);
            let l = ids.len();
            assert_eq!(p.t, want[..l], "{name}: T");
            assert_eq!(p.h, want[l..2 * l], "{name}: H");
            assert_eq!(p.w, want[2 * l..], "{name}: W");
        }
    }

    #[test]
    fn text_only_video_and_extension() {
        assert_eq!(Positions::from_token_types(&[0, 0, 0], &[], &[], 2).unwrap(), Positions::text(3));
        // A 2-frame video split into two single-frame runs separated by text (a timestamp).
        let types = [0, 2, 2, 2, 2, 0, 2, 2, 2, 2, 0];
        let p = Positions::from_token_types(&types, &[], &[[2, 4, 4]], 2).unwrap();
        assert_eq!(p.t, vec![0, 1, 1, 1, 1, 3, 4, 4, 4, 4, 6]);
        assert_eq!(p.h, vec![0, 1, 1, 2, 2, 3, 4, 4, 5, 5, 6]);
        assert_eq!(p.w, vec![0, 1, 2, 1, 2, 3, 4, 5, 4, 5, 6]);
        let mut q = p.clone();
        q.extend_text(2);
        assert_eq!(&q.t[11..], &[7, 8]);
        assert!(Positions::from_token_types(&[1, 1, 1], &[[1, 4, 4]], &[], 2).unwrap_err().to_string().contains("needs 4 pad tokens"));
        assert!(Positions::from_token_types(&[1, 1, 1, 1], &[], &[], 2).is_err());
        assert!(Positions::from_token_types(&[0], &[[1, 2, 2]], &[], 2).is_err());
    }

    #[test]
    fn interpolation_taps_are_align_corners() {
        // side 5 to 4 (shrink): src = i·4/3.
        let m = interp_matrix(4, 5);
        let rows: Vec<Vec<f32>> = m.chunks(5).map(|r| r.to_vec()).collect();
        assert_eq!(rows[0], vec![1.0, 0.0, 0.0, 0.0, 0.0]);
        assert_eq!(rows[3], vec![0.0, 0.0, 0.0, 0.0, 1.0]);
        assert!((rows[1][1] - (1.0 - 1.0 / 3.0)).abs() < 1e-6 && (rows[1][2] - 1.0 / 3.0).abs() < 1e-6);
        // A grid of 1 maps to the first row; every row sums to 1.
        assert_eq!(interp_matrix(1, 7)[0], 1.0);
        for r in interp_matrix(9, 7).chunks(7) {
            assert!((r.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        }
    }
}
