//! Kernel variants chosen per adapter from its type, features and limits.
//! lavapipe/llvmpipe runs a workgroup as SIMD loops on CPU cores, where
//! workgroup memory and barriers are costly, so CPU adapters get register-
//! blocked kernels without shared memory; GPUs get shared-memory tiles.
//! Every variant is tested; env vars force the fallbacks:
//! `SGWAM_KERNELS=gpu|cpu|naive`, `SGWAM_NO_SUBGROUPS=1`, `SGWAM_NO_F16=1`,
//! `SGWAM_NO_TEXTURES=1`, `SGWAM_NO_TEXTURE_COPIES=1`, `SGWAM_NO_FLASH_ATTENTION=1`,
//! `SGWAM_NO_LINEAR_FUSIONS=1`.

use super::device::AdapterSummary;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize)]
pub enum Tiling {
    /// Shared-memory tiles, workgroup-cooperative reductions (real GPUs).
    Gpu,
    /// Register blocking, one thread per row, no workgroup memory (CPU adapters).
    Cpu,
    /// One thread per output element: the baseline benches compare against.
    Naive,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize)]
pub struct Variants {
    pub tiling: Tiling,
    /// Subgroup reductions (only with `Tiling::Gpu`, where workgroups cooperate).
    pub subgroups: bool,
    /// `SHADER_F16` is present. No kernel computes in f16 (16-bit weights are unpacked to f32
    /// with `unpack2x16float` or a shift either way): `linear_tiled` in f16 arithmetic missed the
    /// goldens' 1e-3 against PyTorch (7.4e-3 on Qwen3.5, `docs/kernel_speed.md`). The flag stays
    /// so that a kernel that keeps f32 accuracy can be tested under it.
    pub f16: bool,
    /// CPU-adapter linears read x and the weights from read-only storage
    /// textures (llvmpipe loads a texel for all lanes at once, a storage
    /// buffer lane by lane); needs subgroups of 8 or 16, see `kernels::linear`.
    pub textures: bool,
    /// With `textures`: operands whose rows are texture rows exactly go into their textures by a
    /// device copy (lavapipe: a memcpy) instead of a pack dispatch, which loads the storage
    /// buffer lane by lane; see `LowerCx::copies_rows`), and strided copies of contiguous
    /// blocks are device copies instead of copy dispatches (`LowerCx::copy_blocks`).
    pub copies: bool,
    /// With `Tiling::Gpu`: attention over 64 or more queries with d ≤ 128 takes the query-tiled
    /// flash kernel (`attn_flash`: each K/V tile read once per 64 queries) instead of one
    /// workgroup per query (`attn_wg`); see `kernels::attention::gpu_entry`.
    pub flash: bool,
    /// With `Tiling::Gpu`: the fusions only the tiled linear runs. An AdaLN modulate, RMSNorm or
    /// LayerNorm that linears alone read runs inside each of them, which normalise x's rows as
    /// they load them (`prologue.rs`); a concat `[other ; y]` is written by the linear that makes
    /// y, which also copies other's rows (`epilogue.rs`, `ConcatFold`); an Euler step without CFG
    /// is stored by the linear that makes its velocity (`EulerFold`); a GLU's gate linear runs
    /// inside its up linear (`glu_pair.rs`). One dispatch and one round trip through memory fewer
    /// each, where the action steps are launch-bound.
    pub linear_fusions: bool,
}

fn env_on(k: &str) -> bool {
    std::env::var(k).map(|v| v != "0" && !v.is_empty()).unwrap_or(false)
}

impl Variants {
    pub fn choose(a: &AdapterSummary, features: wgpu::Features) -> Variants {
        let tiling = match std::env::var("SGWAM_KERNELS").ok().as_deref() {
            Some("gpu") => Tiling::Gpu,
            Some("cpu") => Tiling::Cpu,
            Some("naive") => Tiling::Naive,
            _ if a.device_type == wgpu::DeviceType::Cpu => Tiling::Cpu,
            _ => Tiling::Gpu,
        };
        let subgroups = features.contains(wgpu::Features::SUBGROUP) && !env_on("SGWAM_NO_SUBGROUPS");
        let textures = tiling == Tiling::Cpu && subgroups && a.supports_texture_linears() && !env_on("SGWAM_NO_TEXTURES");
        Variants {
            tiling,
            subgroups,
            f16: features.contains(wgpu::Features::SHADER_F16) && !env_on("SGWAM_NO_F16"),
            textures,
            copies: textures && !env_on("SGWAM_NO_TEXTURE_COPIES"),
            flash: !env_on("SGWAM_NO_FLASH_ATTENTION"),
            linear_fusions: !env_on("SGWAM_NO_LINEAR_FUSIONS"),
        }
    }

    /// Every combination the device supports (for the conformance suite).
    pub fn all_supported(features: wgpu::Features) -> Vec<Variants> {
        let sg = features.contains(wgpu::Features::SUBGROUP) && !env_on("SGWAM_NO_SUBGROUPS");
        let f16 = features.contains(wgpu::Features::SHADER_F16) && !env_on("SGWAM_NO_F16");
        let flash = !env_on("SGWAM_NO_FLASH_ATTENTION");
        let linear_fusions = !env_on("SGWAM_NO_LINEAR_FUSIONS");
        let mut v = vec![
            Variants { tiling: Tiling::Cpu, subgroups: false, f16: false, textures: false, copies: false, flash, linear_fusions },
            Variants { tiling: Tiling::Gpu, subgroups: false, f16: false, textures: false, copies: false, flash, linear_fusions },
            Variants { tiling: Tiling::Naive, subgroups: false, f16: false, textures: false, copies: false, flash, linear_fusions },
        ];
        if sg {
            v.push(Variants { tiling: Tiling::Gpu, subgroups: true, f16: false, textures: false, copies: false, flash, linear_fusions });
        }
        if f16 {
            v.push(Variants { tiling: Tiling::Gpu, subgroups: sg, f16: true, textures: false, copies: false, flash, linear_fusions });
        }
        // What a CPU adapter (lavapipe) runs by default, with and without the
        // texture linears (which take effect only with subgroups of 8 or 16).
        if sg || f16 {
            v.push(Variants { tiling: Tiling::Cpu, subgroups: sg, f16, textures: false, copies: false, flash, linear_fusions });
        }
        if sg && !env_on("SGWAM_NO_TEXTURES") {
            v.push(Variants {
                tiling: Tiling::Cpu,
                subgroups: sg,
                f16,
                textures: true,
                copies: !env_on("SGWAM_NO_TEXTURE_COPIES"),
                flash,
                linear_fusions,
            });
        }
        v
    }

    pub fn describe(&self) -> String {
        format!(
            "tiling={:?} subgroups={} f16={} textures={}{}{}{}",
            self.tiling,
            if self.subgroups { "on" } else { "off" },
            if self.f16 { "on" } else { "off" },
            if self.textures { "on" } else { "off" },
            if self.textures && !self.copies { " copies=off" } else { "" },
            if self.tiling == Tiling::Gpu && !self.flash { " flash=off" } else { "" },
            if self.tiling == Tiling::Gpu && !self.linear_fusions { " linear_fusions=off" } else { "" }
        )
    }

    /// Whether reductions use subgroup operations.
    pub fn use_subgroups(&self) -> bool {
        self.subgroups && self.tiling == Tiling::Gpu
    }

    /// Whether norms, modulates, concats, Euler steps and GLU gate linears fold into the tiled
    /// linears (`linear_fusions`).
    pub fn fuses_linears(&self) -> bool {
        self.linear_fusions && self.tiling == Tiling::Gpu
    }
}
