//! Sanity bounds of the bundle settings that size allocations: layer counts, widths, head
//! counts, the action chunk, preprocessor pixel counts, the T5 sequence length. A manifest
//! within the bounds can still be wrong, but it can no longer ask for an allocation of tens
//! of GB (or a parameter list of billions of entries) before anything else is checked.
//!
//! The bounds sit one to two orders of magnitude above the largest published model of each
//! family (Qwen3.5, T5 v1.1 XXL, LTX-Video), so no real checkpoint meets them; docs/limits.md
//! lists them. They are checked first in `Bundle::load`, before the expected tensor lists are
//! derived from the configs.

use serde_json::Value;

/// (dotted path inside the component's config, largest allowed value). Arrays of integers are
/// checked element-wise; absent fields are left to the model's own config checks.
pub type FieldBounds = &'static [(&'static str, u64)];

const K: u64 = 1 << 10;
const M: u64 = 1 << 20;

/// Qwen3.5 `config.json` (largest published: hidden 5120, 64 layers, vocab 248k).
pub const PLANNER: FieldBounds = &[
    ("text_config.hidden_size", 64 * K),
    ("text_config.intermediate_size", 256 * K),
    ("text_config.num_hidden_layers", 512),
    ("text_config.num_attention_heads", K),
    ("text_config.num_key_value_heads", K),
    ("text_config.head_dim", 4 * K),
    ("text_config.vocab_size", 4 * M),
    ("text_config.linear_num_key_heads", K),
    ("text_config.linear_num_value_heads", K),
    ("text_config.linear_key_head_dim", 4 * K),
    ("text_config.linear_value_head_dim", 4 * K),
    ("text_config.linear_conv_kernel_dim", 64),
    ("text_config.max_position_embeddings", 16 * M),
    ("vision_config.depth", 512),
    ("vision_config.hidden_size", 64 * K),
    ("vision_config.intermediate_size", 256 * K),
    ("vision_config.num_heads", K),
    ("vision_config.num_position_embeddings", 4 * M),
    ("vision_config.out_hidden_size", 64 * K),
    ("vision_config.patch_size", 256),
    ("vision_config.spatial_merge_size", 16),
    ("vision_config.temporal_patch_size", 16),
    ("vision_config.in_channels", 16),
];

/// The planner's `preprocessor_config.json` (Qwen's own: 16 Mi pixels at most).
pub const PREPROCESSOR: FieldBounds = &[
    ("patch_size", 256),
    ("merge_size", 16),
    ("temporal_patch_size", 16),
    ("size.longest_edge", 64 * M),
    ("size.shortest_edge", 64 * M),
    ("max_pixels", 64 * M),
    ("min_pixels", 64 * M),
];

/// T5 v1.1 encoder `config.json` (XXL: d_model 4096, d_ff 10240, 24 layers).
pub const TEXT_ENCODER: FieldBounds = &[
    ("d_model", 64 * K),
    ("d_ff", 256 * K),
    ("d_kv", 4 * K),
    ("num_heads", K),
    ("num_layers", 512),
    ("vocab_size", 4 * M),
    ("relative_attention_num_buckets", 4 * K),
    ("relative_attention_max_distance", M),
    ("max_length", 64 * K),
];

/// LTX-Video VAE `config.json`.
pub const VAE: FieldBounds = &[
    ("block_out_channels", 64 * K),
    ("decoder_block_out_channels", 64 * K),
    ("layers_per_block", 256),
    ("decoder_layers_per_block", 256),
    ("latent_channels", 64 * K),
    ("in_channels", 64),
    ("out_channels", 64),
    ("patch_size", 64),
    ("patch_size_t", 64),
    ("upsample_factor", 64),
];

/// The SG-WAM config (docs/sgwam_heads.md §1): LTX-Video DiT, action expert, heads.
pub const WAM: FieldBounds = &[
    ("planner.hidden_size", 64 * K),
    ("planner.num_query_tokens", 64 * K),
    ("planner.num_keyframes", 1024),
    ("resampler.grid_size", 1024),
    ("resampler.hidden_size", 64 * K),
    ("resampler.num_layers", 512),
    ("resampler.num_heads", K),
    ("resampler.mlp_ratio", 64),
    ("resampler.out_dim_tg", 64 * K),
    ("resampler.out_dim_spa", 64 * K),
    ("transformer.in_channels", 64 * K),
    ("transformer.out_channels", 64 * K),
    ("transformer.num_attention_heads", K),
    ("transformer.attention_head_dim", 4 * K),
    ("transformer.cross_attention_dim", 256 * K),
    ("transformer.num_layers", 512),
    ("transformer.caption_channels", 64 * K),
    ("transformer.patch_size", 64),
    ("transformer.patch_size_t", 64),
    ("action_expert.hidden_size", 64 * K),
    ("action_expert.num_layers", 512),
    ("action_expert.ffn_mult", 64),
    ("action_expert.action_dim", 4 * K),
    ("action_expert.state_dim", 4 * K),
    ("action_expert.action_horizon", 64 * K),
];

/// Most camera views a bundle may list (each view is a planner image and a VAE frame).
pub const MAX_CAMERAS: usize = 64;

/// Every `vae_frame` side is a multiple of this: the LTX-Video VAE's spatial compression (4 × 4
/// patchify, then three 2× downsamplings; diffusers' `VideoProcessor(vae_scale_factor=32)`).
pub const VAE_FRAME_MULTIPLE: usize = 32;

/// Largest `vae_frame` side: almost 6× the long side of the LTX pipelines' default frame
/// (512 × 704 in diffusers), so no real setting meets it.
pub const MAX_VAE_FRAME_SIDE: usize = 4096;

/// Problems of a manifest's `vae_frame` (sides positive, multiples of `VAE_FRAME_MULTIPLE`,
/// at most `MAX_VAE_FRAME_SIDE`), each naming `file` and the field.
pub fn vae_frame_problems(file: &str, f: &super::manifest::VaeFrame) -> Vec<String> {
    let mut out = vec![];
    for (name, v) in [("height", f.height), ("width", f.width)] {
        let m = VAE_FRAME_MULTIPLE;
        if v == 0 || v % m != 0 {
            let lower = v / m * m;
            let near = if lower == 0 { format!("{m}") } else { format!("{lower} or {}", lower + m) };
            out.push(format!(
                "{file}: vae_frame.{name} = {v} must be a positive multiple of {m}, the VAE's spatial compression (e.g. {near})"
            ));
        } else if v > MAX_VAE_FRAME_SIDE {
            out.push(format!("{file}: vae_frame.{name} = {v} is above the sane maximum {MAX_VAE_FRAME_SIDE}"));
        }
    }
    out
}

/// Walks a JSON object along a dotted path.
fn at<'a>(v: &'a Value, path: &str) -> Option<&'a Value> {
    path.split('.').try_fold(v, |cur, k| cur.get(k))
}

/// Problems of `config` against `bounds`, each naming `file`, the field and its bound.
pub fn problems(file: &str, key: &str, config: &Value, bounds: FieldBounds) -> Vec<String> {
    let mut out = vec![];
    for (path, max) in bounds {
        let Some(v) = at(config, path) else { continue };
        let items: Vec<(String, &Value)> = match v.as_array() {
            Some(a) => a.iter().enumerate().map(|(i, x)| (format!("{path}[{i}]"), x)).collect(),
            None => vec![(path.to_string(), v)],
        };
        for (name, x) in items {
            match x.as_u64() {
                Some(n) if n <= *max => {}
                Some(n) => {
                    out.push(format!("{file}: {key}.{name} = {n} is above the sane maximum {max} (a corrupted or hand-edited config?)"))
                }
                // Negative or fractional sizes: the model's config parser names them; an
                // integer too large for u64 is reported here.
                None if x.as_f64().is_some_and(|f| f >= u64::MAX as f64) => {
                    out.push(format!("{file}: {key}.{name} = {x} is above the sane maximum {max}"))
                }
                None => {}
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_field_and_bound() {
        let cfg = serde_json::json!({"text_config": {"num_hidden_layers": 1_000_000_000u64, "hidden_size": 64}, "x": 1});
        let p = problems("sgwam.json", "components.planner.config", &cfg, PLANNER);
        assert_eq!(p.len(), 1, "{p:?}");
        assert!(p[0].contains("components.planner.config.text_config.num_hidden_layers = 1000000000") && p[0].contains("512"), "{p:?}");
        let arr = serde_json::json!({"block_out_channels": [128, 1u64 << 40]});
        let p = problems("f", "k", &arr, VAE);
        assert!(p.len() == 1 && p[0].contains("block_out_channels[1]"), "{p:?}");
        let big = serde_json::json!({"d_model": 1e300});
        assert_eq!(problems("f", "k", &big, TEXT_ENCODER).len(), 1);
    }

    #[test]
    fn vae_frame_sides_are_checked_by_name() {
        use super::super::manifest::VaeFrame;
        assert!(vae_frame_problems("f", &VaeFrame::default()).is_empty());
        let at = |height, width| vae_frame_problems("sgwam.json", &VaeFrame { height, width, ..VaeFrame::default() });
        assert!(at(480, 640).is_empty() && at(32, 4096).is_empty());
        let p = at(250, 256);
        assert!(p.len() == 1 && p[0].contains("vae_frame.height = 250") && p[0].contains("224 or 256"), "{p:?}");
        let p = at(0, 8192);
        assert_eq!(p.len(), 2, "{p:?}");
        assert!(p[0].contains("vae_frame.height = 0") && p[0].contains("(e.g. 32)"), "{p:?}");
        assert!(p[1].contains("vae_frame.width = 8192 is above the sane maximum 4096"), "{p:?}");
        assert!(at(256, 1 << 40).iter().any(|m| m.contains("vae_frame.width")));
    }
}
