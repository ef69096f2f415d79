//! The planner prompt (SPEC §2, docs/golden/qwen3_5.md §2.2, docs/sgwam_heads.md §3):
//!
//! ```text
//! <|im_start|>user\n  (<|vision_start|> <|image_pad|>×(gh·gw/m²) <|vision_end|>)×images  {instruction}
//! <|im_end|>\n<|im_start|>assistant\n   then K × [Q base | Q tg | Q spa] query-token slots
//! ```
//!
//! Built from ids, so it needs no template engine: the framing tokens come from
//! `ChatIds` (read from a tokenizer, or given), the instruction is tokenized on its own
//! (special tokens split the template, so this equals tokenizing the rendered string).
//! The query slots have no token ids: the planner feeds the `sgwam.queries.*`
//! embeddings there (see `model::heads::queries`). Their text positions continue
//! the last text run (T = H = W advance by one per slot).

use std::ops::Range;

use super::tokenizer::{QwenTokenizer, IMAGE_PAD, IM_END, IM_START, VIDEO_PAD, VISION_END, VISION_START};
use crate::bail;
use crate::error::Result;
use crate::model::heads::config::{Branch, QueryLayout};

/// The ids of the chat template's framing.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ChatIds {
    pub im_start: u32,
    pub im_end: u32,
    pub vision_start: u32,
    pub vision_end: u32,
    pub image_pad: u32,
    pub video_pad: u32,
    /// `user`, `assistant`, `\n` as the tokenizer encodes them.
    pub user: Vec<u32>,
    pub assistant: Vec<u32>,
    pub newline: Vec<u32>,
}

impl ChatIds {
    /// Reads the framing ids from a tokenizer (special tokens by name).
    pub fn from_tokenizer(tok: &QwenTokenizer) -> Result<Self> {
        Ok(ChatIds {
            im_start: tok.token_id(IM_START)?,
            im_end: tok.token_id(IM_END)?,
            vision_start: tok.token_id(VISION_START)?,
            vision_end: tok.token_id(VISION_END)?,
            image_pad: tok.token_id(IMAGE_PAD)?,
            video_pad: tok.token_id(VIDEO_PAD)?,
            user: tok.encode("user")?,
            assistant: tok.encode("assistant")?,
            newline: tok.encode("\n")?,
        })
    }

    /// The real Qwen3.5 vocabulary's ids (SPEC §2; `user` 846, `assistant` 74455, `\n` 198).
    pub fn qwen3_5() -> Self {
        ChatIds {
            im_start: 248045,
            im_end: 248046,
            vision_start: 248053,
            vision_end: 248054,
            image_pad: 248056,
            video_pad: 248057,
            user: vec![846],
            assistant: vec![74455],
            newline: vec![198],
        }
    }

    fn structural(&self) -> [u32; 6] {
        [self.im_start, self.im_end, self.vision_start, self.vision_end, self.image_pad, self.video_pad]
    }
}

/// An image's patch grid (t, gh, gw) as the vision tower sees it (`image_grid_thw`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ImageGrid {
    pub t: usize,
    pub h: usize,
    pub w: usize,
}

impl ImageGrid {
    /// Number of `<|image_pad|>` tokens: t·(gh/m)·(gw/m).
    pub fn merged_tokens(&self, merge: usize) -> usize {
        self.t * (self.h / merge) * (self.w / merge)
    }
}

/// The token ranges of one keyframe copy's query slots.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct QueryCopy {
    pub base: Range<usize>,
    pub tg: Range<usize>,
    pub spa: Range<usize>,
}

impl QueryCopy {
    pub fn range(&self, b: Branch) -> Range<usize> {
        match b {
            Branch::Base => self.base.clone(),
            Branch::Tg => self.tg.clone(),
            Branch::Spa => self.spa.clone(),
        }
    }
}

/// Where the query slots sit in the sequence.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct QuerySlots {
    pub layout: QueryLayout,
    /// All slots: `start .. start + K·3Q` (right after the prompt).
    pub range: Range<usize>,
    pub copies: Vec<QueryCopy>,
}

/// A tokenized prompt.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Prompt {
    /// The chat-template ids (the query slots, if any, follow them and have no ids).
    pub input_ids: Vec<u32>,
    /// Per id: 1 at `<|image_pad|>`, else 0 (upstream's `mm_token_type_ids`).
    pub mm_token_type_ids: Vec<u8>,
    /// The `<|image_pad|>` run of each image (the vision_start/vision_end tokens excluded).
    pub image_spans: Vec<Range<usize>>,
    pub image_grids: Vec<ImageGrid>,
    /// Spatial merge m (pad count per image = t·gh·gw/m²).
    pub merge: usize,
    pub queries: Option<QuerySlots>,
}

impl Prompt {
    /// Sequence length: the ids plus the query slots.
    pub fn len(&self) -> usize {
        self.input_ids.len() + self.queries.as_ref().map_or(0, |q| q.range.len())
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// N_img, the image tokens of all images.
    pub fn num_image_tokens(&self) -> usize {
        self.image_spans.iter().map(|s| s.len()).sum()
    }
    /// `input_ids` as i32 (graph inputs are i32).
    pub fn input_ids_i32(&self) -> Vec<i32> {
        self.input_ids.iter().map(|&i| i as i32).collect()
    }

    /// Appends K copies of the query slots, branches in `layout.order`.
    pub fn with_queries(mut self, layout: QueryLayout) -> Result<Prompt> {
        if self.queries.is_some() {
            bail!(Input, "prompt already has query slots");
        }
        if layout.tokens_per_branch == 0 || layout.copies == 0 {
            bail!(Input, "query layout {layout:?} has no tokens");
        }
        let start = self.input_ids.len();
        let q = layout.tokens_per_branch;
        let copies = (0..layout.copies)
            .map(|k| {
                let c0 = start + k * layout.copy_len();
                let r = |b: Branch| {
                    let o = c0 + layout.branch_offset(b);
                    o..o + q
                };
                QueryCopy { base: r(Branch::Base), tg: r(Branch::Tg), spa: r(Branch::Spa) }
            })
            .collect();
        self.queries = Some(QuerySlots { layout, range: start..start + layout.total(), copies });
        Ok(self)
    }
}

/// Builds the prompt for `images` (their patch grids, in order) and an instruction given as ids.
pub fn build_prompt(ids: &ChatIds, images: &[ImageGrid], merge: usize, instruction: &[u32]) -> Result<Prompt> {
    if merge == 0 {
        bail!(Input, "spatial merge size must be positive");
    }
    if let Some(bad) = instruction.iter().find(|i| ids.structural().contains(i)) {
        bail!(
            Input,
            "instruction contains the template token id {bad} (im_start/im_end/vision/image/video pad): it would corrupt the image splice"
        );
    }
    let mut input_ids = vec![ids.im_start];
    input_ids.extend(&ids.user);
    input_ids.extend(&ids.newline);
    let mut image_spans = Vec::with_capacity(images.len());
    for (j, g) in images.iter().enumerate() {
        if g.t != 1 {
            bail!(Unsupported, "image {j}: grid t = {} (videos are not supported; a still image has t = 1)", g.t);
        }
        if g.h == 0 || g.w == 0 || g.h % merge != 0 || g.w % merge != 0 {
            bail!(Input, "image {j}: patch grid {}×{} is not a positive multiple of the merge size {merge}", g.h, g.w);
        }
        input_ids.push(ids.vision_start);
        let s = input_ids.len();
        input_ids.extend(std::iter::repeat_n(ids.image_pad, g.merged_tokens(merge)));
        image_spans.push(s..input_ids.len());
        input_ids.push(ids.vision_end);
    }
    input_ids.extend_from_slice(instruction);
    input_ids.push(ids.im_end);
    input_ids.extend(&ids.newline);
    input_ids.push(ids.im_start);
    input_ids.extend(&ids.assistant);
    input_ids.extend(&ids.newline);
    let mm_token_type_ids = input_ids.iter().map(|&i| u8::from(i == ids.image_pad)).collect();
    Ok(Prompt { input_ids, mm_token_type_ids, image_spans, image_grids: images.to_vec(), merge, queries: None })
}

/// `build_prompt` with the instruction text tokenized by `tok` (framing ids from `tok` too).
pub fn build_prompt_text(tok: &QwenTokenizer, images: &[ImageGrid], merge: usize, instruction: &str) -> Result<Prompt> {
    let ids = ChatIds::from_tokenizer(tok)?;
    build_prompt(&ids, images, merge, &tok.encode(instruction)?)
}

/// The rendered chat template (what upstream's `apply_chat_template` + processor expansion
/// would tokenize), for checks: encoding it must give `build_prompt_text`'s ids.
pub fn render_prompt(images: &[ImageGrid], merge: usize, instruction: &str) -> String {
    let mut s = format!("{IM_START}user\n");
    for g in images {
        s.push_str(VISION_START);
        for _ in 0..g.merged_tokens(merge) {
            s.push_str(IMAGE_PAD);
        }
        s.push_str(VISION_END);
    }
    s.push_str(instruction);
    s.push_str(&format!("{IM_END}\n{IM_START}assistant\n"));
    s
}
