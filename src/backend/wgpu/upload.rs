//! Weights on the device. A weight consumed by a linear is stored transposed
//! ([K, N], columns padded to 8) so that neighbouring invocations read
//! neighbouring words; 16-bit dtypes stay packed two to a word. Any weight
//! larger than one storage binding is split into chunks (columns for linear
//! weights, rows for tables), each its own buffer and dispatch. On CPU
//! adapters with the texture variant, linear weights are read-only storage
//! textures instead (`Layout::LinearTex`, see `upload_linear_tex`).

use super::device::Gpu;
use super::pool;
use crate::bail;
use crate::error::Result;
use crate::tensor::DType;
use crate::weights::Weight;

pub struct Chunk {
    pub buf: wgpu::Buffer,
    /// First column (linear layout) or row (table layout) held.
    pub start: usize,
    pub count: usize,
    /// Padded row length of the chunk in elements (linear layout).
    pub ldw: usize,
}

/// One texture of a `Layout::LinearTex` weight: columns start..start + count.
pub struct TexChunk {
    pub view: wgpu::TextureView,
    pub start: usize,
    pub count: usize,
    _texture: wgpu::Texture,
}

/// How a weight's values are arranged on the device.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Layout {
    /// Transposed [K, ldw] column chunks, for linear kernels.
    Linear,
    /// Rows as stored, in its dtype, row chunks (gather tables).
    Table,
    /// Rows as stored, widened to f32, one buffer.
    Widened,
    /// Texel (k, q) = columns q·c .. q·c + c - 1 at row k (c = 4 for f32, 8 for
    /// 16-bit dtypes packed two a word), zero-padded: the texture linears.
    LinearTex,
}

pub struct GpuWeight {
    pub layout: Layout,
    pub dtype: DType,
    pub shape: Vec<usize>,
    pub chunks: Vec<Chunk>,
    /// The textures of a `Layout::LinearTex` weight (`chunks` is empty then).
    pub tex: Vec<TexChunk>,
}

impl GpuWeight {
    pub fn bytes(&self) -> u64 {
        let tex: u64 = self.tex.iter().map(|t| pool::texture_bytes(&t._texture)).sum();
        self.chunks.iter().map(|c| c.buf.size()).sum::<u64>() + tex
    }
}

fn make_buffer(gpu: &Gpu, bytes: &[u8], label: &str) -> wgpu::Buffer {
    let size = (bytes.len() as u64).max(16).next_multiple_of(16);
    let buf = pool::create(&gpu.device, &gpu.counters, size, pool::USAGE, label);
    // write_buffer needs a multiple of 4 bytes.
    if bytes.len().is_multiple_of(4) {
        gpu.queue.write_buffer(&buf, 0, bytes);
    } else {
        let mut padded = bytes.to_vec();
        padded.resize(bytes.len().next_multiple_of(4), 0);
        gpu.queue.write_buffer(&buf, 0, &padded);
    }
    super::counters::Counters::add(&gpu.counters.bytes_uploaded, bytes.len() as u64);
    gpu.staged(bytes.len() as u64);
    buf
}

/// A plain f32 buffer (widened weights, constants).
pub fn upload_f32(gpu: &Gpu, data: &[f32], what: &str) -> Result<wgpu::Buffer> {
    let bytes: &[u8] = bytemuck::cast_slice(data);
    if bytes.len() as u64 > gpu.max_binding() {
        bail!(Device, "{what}: {} bytes exceed the device's storage binding limit of {} bytes", bytes.len(), gpu.max_binding());
    }
    Ok(make_buffer(gpu, bytes, what))
}

/// A weight widened to f32, in one buffer.
pub fn upload_widened(gpu: &Gpu, name: &str, w: &Weight) -> Result<GpuWeight> {
    let data = w.to_f32()?;
    let buf = upload_f32(gpu, &data, name)?;
    Ok(GpuWeight {
        layout: Layout::Widened,
        dtype: DType::F32,
        shape: w.shape.clone(),
        chunks: vec![Chunk { buf, start: 0, count: *w.shape.first().unwrap_or(&1), ldw: 0 }],
        tex: vec![],
    })
}

/// A [V, D] table kept in its dtype, split by rows where it exceeds a binding.
pub fn upload_table(gpu: &Gpu, name: &str, w: &Weight) -> Result<GpuWeight> {
    let (v, d) = (w.shape[0], w.shape[1]);
    let es = w.dtype.size();
    let row_bytes = d * es;
    let rows_per = ((gpu.max_binding() as usize - 16) / row_bytes).max(1);
    let bytes = w.bytes()?;
    let mut chunks = vec![];
    let mut r0 = 0;
    while r0 < v {
        let n = rows_per.min(v - r0);
        let buf = make_buffer(gpu, &bytes[r0 * row_bytes..(r0 + n) * row_bytes], name);
        chunks.push(Chunk { buf, start: r0, count: n, ldw: d });
        r0 += n;
    }
    Ok(GpuWeight { layout: Layout::Table, dtype: w.dtype, shape: w.shape.clone(), chunks, tex: vec![] })
}

/// A linear weight [N, K] stored as transposed column chunks [K, ldw]. Higher-rank
/// weights (conv kernels [N, C, kt, kh, kw]) are read as [N, C·kt·kh·kw].
pub fn upload_linear(gpu: &Gpu, name: &str, w: &Weight) -> Result<GpuWeight> {
    let n = w.shape[0];
    let k = w.numel() / n.max(1);
    let es = w.dtype.size();
    let max_cols = (gpu.max_binding() as usize / (k * es)) / 8 * 8;
    if max_cols == 0 {
        bail!(Device, "{name}: one column of {k} values exceeds the storage binding limit");
    }
    let bytes = w.bytes()?;
    let mut chunks = vec![];
    let mut n0 = 0;
    while n0 < n {
        let nc = max_cols.min(n - n0);
        let ldw = nc.next_multiple_of(8);
        let mut t = vec![0u8; k * ldw * es];
        for c in 0..nc {
            let src = &bytes[(n0 + c) * k * es..(n0 + c + 1) * k * es];
            for kk in 0..k {
                let o = (kk * ldw + c) * es;
                t[o..o + es].copy_from_slice(&src[kk * es..(kk + 1) * es]);
            }
        }
        let buf = make_buffer(gpu, &t, name);
        chunks.push(Chunk { buf, start: n0, count: nc, ldw });
        n0 += nc;
    }
    Ok(GpuWeight { layout: Layout::Linear, dtype: w.dtype, shape: w.shape.clone(), chunks, tex: vec![] })
}

/// Texels along k of a `Layout::LinearTex` weight (and 4× the x texture's
/// width): K rounded up to the kernels' blocks of 4 · `lanes` (`tex_lanes`).
pub fn tex_width(k: usize, lanes: usize) -> usize {
    k.next_multiple_of(4 * lanes)
}

/// The subgroup size the texture linears run at on this adapter (`broadcast_lanes`; 8 where it
/// has none, which only the layout's padding then follows: no texture linear runs there).
pub fn tex_lanes(gpu: &Gpu) -> usize {
    gpu.adapter.broadcast_lanes().unwrap_or(8) as usize
}

/// A linear weight [N, K] as `Layout::LinearTex` textures: texel (k, q) holds
/// columns q·c .. q·c + c - 1 (c = 16 bytes / element size) at row k, rows of
/// texels padded to the subgroup size (`tex_lanes`: a subgroup wholly past n
/// leaves before it loads) and k
/// to `tex_width`, with zeros, so that the kernels read no texel out of bounds. Columns beyond
/// the device's texture height go to further textures. Uploaded in bands of
/// 64 texel rows so that the host copy stays small. A conv kernel's k runs
/// tap-major (tap·Cin + ci, see shaders/conv3d_tex.wgsl).
pub fn upload_linear_tex(gpu: &Gpu, name: &str, w: &Weight) -> Result<GpuWeight> {
    let (n, k) = (w.shape[0], w.numel() / w.shape[0].max(1));
    let es = w.dtype.size();
    let cpt = 16 / es;
    let lanes = tex_lanes(gpu);
    let width = tex_width(k, lanes);
    let max_dim = gpu.limits.max_texture_dimension_2d as usize;
    if width > max_dim {
        bail!(Device, "{name}: K = {k} exceeds the device's texture width of {max_dim}");
    }
    let format = if w.dtype == DType::F32 { wgpu::TextureFormat::Rgba32Float } else { wgpu::TextureFormat::Rgba32Uint };
    let rows_per = max_dim / 64 * 64;
    // A conv kernel [N, Cin, kt, kh, kw] goes tap-major (k = tap·Cin + ci, conv_im2col's order)
    // instead of the checkpoint's ci·taps + tap.
    let (cin, taps) = if w.shape.len() == 5 { (w.shape[1], w.shape[2..].iter().product::<usize>()) } else { (k, 1) };
    let tex_k = |kk: usize| (kk % taps) * cin + kk / taps;
    let bytes = w.bytes()?;
    let mut tex = vec![];
    let mut n0 = 0;
    while n0 < n {
        let nc = (rows_per * cpt).min(n - n0);
        let height = nc.div_ceil(cpt).next_multiple_of(lanes);
        let texture = pool::create_texture(&gpu.device, &gpu.counters, width, height, format, name);
        for band in (0..height).step_by(64) {
            let band_rows = 64.min(height - band);
            let mut t = vec![0u8; band_rows * width * 16];
            for q in 0..band_rows {
                for j in 0..cpt {
                    let c = (band + q) * cpt + j;
                    if c >= nc {
                        break;
                    }
                    let src = &bytes[(n0 + c) * k * es..(n0 + c + 1) * k * es];
                    for kk in 0..k {
                        let o = (q * width + tex_k(kk)) * 16 + j * es;
                        t[o..o + es].copy_from_slice(&src[kk * es..(kk + 1) * es]);
                    }
                }
            }
            gpu.queue.write_texture(
                wgpu::TexelCopyTextureInfo {
                    texture: &texture,
                    mip_level: 0,
                    origin: wgpu::Origin3d { x: 0, y: band as u32, z: 0 },
                    aspect: wgpu::TextureAspect::All,
                },
                &t,
                wgpu::TexelCopyBufferLayout { offset: 0, bytes_per_row: Some((width * 16) as u32), rows_per_image: Some(band_rows as u32) },
                wgpu::Extent3d { width: width as u32, height: band_rows as u32, depth_or_array_layers: 1 },
            );
            super::counters::Counters::add(&gpu.counters.bytes_uploaded, t.len() as u64);
            gpu.staged(t.len() as u64);
        }
        let view = texture.create_view(&Default::default());
        tex.push(TexChunk { view, start: n0, count: nc, _texture: texture });
        n0 += nc;
    }
    Ok(GpuWeight { layout: Layout::LinearTex, dtype: w.dtype, shape: w.shape.clone(), chunks: vec![], tex })
}
