//! Qwen3.5 VLM trunk (SPEC §2; reference walkthrough docs/golden/qwen3_5.md): the
//! vision tower and the hybrid Gated DeltaNet / gated-attention decoder, built as
//! graphs for either backend. No lm_head: the planner reads final hidden states.
//!
//! Pieces for the planner: [`vision_tower`] (pixel rows of several images →
//! image embeddings), [`embed_tokens`], [`splice_images`], [`decoder`] (batch B,
//! extra rows such as query tokens appended by the caller, positions from
//! [`Positions`]); [`trunk`] wires them for one prompt (what `sgwam verify` runs).
//! The planner's front end: [`tokenizer`], [`prompt`] (chat template, query
//! slots), [`preprocess`] (smart_resize, normalization, patch order).

pub mod config;
pub mod deltanet;
pub mod positions;
pub mod preprocess;
pub mod prompt;
pub mod text;
pub mod tokenizer;
pub mod vision;

use std::path::Path;

pub use config::{LayerType, Qwen35Config, TextConfig, VisionAct, VisionConfig};
pub use positions::{token_types, Positions};
pub use text::{decoder, decoder_full, embed_tokens, splice_images};
pub use vision::{vision_tower, vision_tower_full, VisionOut};

use crate::bail;
use crate::error::Result;
use crate::graph::{GraphBuilder, Var};
use crate::tensor::DType;
use crate::weights::WeightStore;

/// Graph input names used by [`trunk`].
pub const INPUT_IDS: &str = "input_ids";
pub const PIXEL_VALUES: &str = "pixel_values";

/// A checkpoint: its config and weights (with the derived tensors of
/// [`prepare_weights`] added).
pub struct Qwen35 {
    pub config: Qwen35Config,
    pub weights: WeightStore,
}

impl Qwen35 {
    /// Loads `config.json` and the safetensors of a checkpoint directory as upstream
    /// publishes it (`model.language_model.*`, `model.visual.*`).
    pub fn load(dir: &Path) -> Result<Self> {
        let config = Qwen35Config::load(dir)?;
        let mut weights = WeightStore::new();
        weights.load_dir(dir)?;
        prepare_weights(&mut weights, &config)?;
        Ok(Qwen35 { config, weights })
    }
}

/// Every tensor (name, shape) a checkpoint of `cfg` holds, learned from the model code: the trunk
/// is built over a one-image prompt with a recording builder, and the derived patch-embed linear
/// is named as the Conv3d kernel it is made from (`vision::checkpoint_name`).
pub fn checkpoint_params(cfg: &Qwen35Config) -> Result<Vec<(String, Vec<usize>)>> {
    let m = cfg.vision.spatial_merge_size;
    let grid = [1, m, m];
    let ids = [cfg.vision_start_token_id, cfg.image_token_id, cfg.vision_end_token_id, 0];
    let empty = WeightStore::new();
    let mut b = GraphBuilder::recording(&empty);
    trunk(&mut b, cfg, &ids, None, &[grid])?;
    let mut out: Vec<(String, Vec<usize>)> = vec![];
    for (name, shape) in b.recorded() {
        let (name, shape) = vision::checkpoint_name(&cfg.vision, name, shape);
        if !out.iter().any(|(n, _)| *n == name) {
            out.push((name, shape));
        }
    }
    Ok(out)
}

/// Adds the derived tensors the graphs read (the patch-embed Conv3d kernel as a
/// linear weight, see `vision::prepare_weights`). Call once after loading a store.
pub fn prepare_weights(store: &mut WeightStore, cfg: &Qwen35Config) -> Result<()> {
    vision::prepare_weights(store, &cfg.vision)
}

/// What [`trunk`] built.
pub struct TrunkOut {
    /// [1, L, H] after the final norm.
    pub last_hidden_state: Var,
    /// [Σ pads, H] merger output of all images (None without images).
    pub image_embeds: Option<Var>,
    /// [1, L, H] the decoder input (token embeddings with image rows spliced in).
    pub inputs_embeds: Var,
    /// Every decoder layer's output [1, L, H] (before the final norm).
    pub layers: Vec<Var>,
    pub vision: Option<VisionOut>,
    pub positions: Positions,
}

/// The whole trunk for one prompt (batch 1): graph inputs `input_ids` [1, L] (i32) and,
/// with images, `pixel_values` [N, C·tp·p·p] for `grids` (t, gh, gw) per image.
/// `mm_token_type_ids` defaults to the one derived from the ids. The token layout
/// (pad positions, M-RoPE positions) is fixed at build time from `input_ids`.
pub fn trunk(
    b: &mut GraphBuilder,
    cfg: &Qwen35Config,
    input_ids: &[i32],
    mm_token_type_ids: Option<&[i32]>,
    grids: &[[usize; 3]],
) -> Result<TrunkOut> {
    let l = input_ids.len();
    if l == 0 {
        bail!(Input, "trunk: empty input_ids");
    }
    let types = match mm_token_type_ids {
        Some(t) if t.len() != l => bail!(Input, "trunk: mm_token_type_ids has {} entries for {l} input_ids", t.len()),
        Some(t) => t.to_vec(),
        None => token_types(input_ids, cfg.image_token_id, cfg.video_token_id),
    };
    for (i, (&id, &t)) in input_ids.iter().zip(&types).enumerate() {
        if (id == cfg.image_token_id) != (t == positions::IMAGE) {
            bail!(Input, "trunk: token {i} (id {id}) and mm_token_type_ids {t} disagree about the image pad id {}", cfg.image_token_id);
        }
    }
    let m = cfg.vision.spatial_merge_size;
    let positions = Positions::from_token_types(&types, grids, &[], m)?;
    let ids = b.input(INPUT_IDS, &[1, l], DType::I32);
    let emb = embed_tokens(b, &cfg.text, ids)?;
    let (image_embeds, vision, inputs_embeds) = if grids.is_empty() {
        (None, None, emb)
    } else {
        let n = vision::check_grids(&cfg.vision, grids)?;
        let px = b.input(PIXEL_VALUES, &[n, cfg.vision.patch_dim()], DType::F32);
        let vo = vision_tower_full(b, &cfg.vision, px, grids)?;
        let pad: Vec<bool> = input_ids.iter().map(|&t| t == cfg.image_token_id).collect();
        let spliced = splice_images(b, emb, vo.image_embeds, &[pad])?;
        (Some(vo.image_embeds), Some(vo), spliced)
    };
    let (last_hidden_state, layers) = decoder_full(b, &cfg.text, inputs_embeds, &positions)?;
    Ok(TrunkOut { last_hidden_state, image_embeds, inputs_embeds, layers, vision, positions })
}
