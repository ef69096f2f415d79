//! A pool of device buffers. Creating and first binding a buffer is expensive,
//! so executables take buffers from here and give them back when dropped.

use std::sync::{Arc, Mutex};

use super::counters::Counters;

pub const USAGE: wgpu::BufferUsages = wgpu::BufferUsages::STORAGE.union(wgpu::BufferUsages::COPY_SRC).union(wgpu::BufferUsages::COPY_DST);

pub struct Pool {
    free: Mutex<Vec<wgpu::Buffer>>,
    counters: Arc<Counters>,
}

impl Pool {
    pub fn new(counters: Arc<Counters>) -> Self {
        Pool { free: Mutex::new(vec![]), counters }
    }

    /// A storage buffer of at least `size` bytes (reused if one within 2× is free).
    pub fn acquire(&self, device: &wgpu::Device, size: u64) -> wgpu::Buffer {
        let size = size.max(16).next_multiple_of(16);
        let mut free = self.free.lock().unwrap();
        let best =
            free.iter().enumerate().filter(|(_, b)| b.size() >= size && b.size() <= size * 2).min_by_key(|(_, b)| b.size()).map(|(i, _)| i);
        if let Some(i) = best {
            return free.swap_remove(i);
        }
        drop(free);
        create(device, &self.counters, size, USAGE, "sgwam.pool")
    }

    pub fn release(&self, b: wgpu::Buffer) {
        self.free.lock().unwrap().push(b);
    }

    pub fn free_bytes(&self) -> u64 {
        self.free.lock().unwrap().iter().map(|b| b.size()).sum()
    }
}

/// Creates a buffer and counts it.
pub fn create(device: &wgpu::Device, counters: &Counters, size: u64, usage: wgpu::BufferUsages, label: &str) -> wgpu::Buffer {
    Counters::add(&counters.buffers_created, 1);
    Counters::add(&counters.bytes_allocated, size);
    device.create_buffer(&wgpu::BufferDescriptor { label: Some(label), size, usage, mapped_at_creation: false })
}

/// Device bytes of a texture of 16-byte texels (the only kind the engine makes).
pub fn texture_bytes(t: &wgpu::Texture) -> u64 {
    t.width() as u64 * t.height() as u64 * 16
}

/// A 2-D texture of `width` × `height` 16-byte texels (counted with the buffers).
pub fn create_texture(
    device: &wgpu::Device,
    counters: &Counters,
    width: usize,
    height: usize,
    format: wgpu::TextureFormat,
    label: &str,
) -> wgpu::Texture {
    let t = device.create_texture(&wgpu::TextureDescriptor {
        label: Some(label),
        size: wgpu::Extent3d { width: width as u32, height: height as u32, depth_or_array_layers: 1 },
        mip_level_count: 1,
        sample_count: 1,
        dimension: wgpu::TextureDimension::D2,
        format,
        // COPY_SRC: the block copies' bounce textures are read back into buffers.
        usage: wgpu::TextureUsages::STORAGE_BINDING | wgpu::TextureUsages::COPY_DST | wgpu::TextureUsages::COPY_SRC,
        view_formats: &[],
    });
    Counters::add(&counters.buffers_created, 1);
    Counters::add(&counters.bytes_allocated, texture_bytes(&t));
    t
}
