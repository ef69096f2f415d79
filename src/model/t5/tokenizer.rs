//! The T5 tokenizer: a checkpoint's `tokenizer.json` (a SentencePiece Unigram
//! model) read with the `tokenizers` crate, plus the instruction handling of
//! diffusers' LTX pipelines: the text's pieces truncated to `max_length − 1`,
//! EOS appended, padded with the pad id to `max_length`; the mask is 1 for the
//! pieces and EOS, 0 for pads (HF `padding="max_length", truncation=True`).
//!
//! The tiny preset's tokenizer (`assets/tiny/t5_tokenizer.json`) is made by
//! `tiny_tokenizer_json()` below, in the layout of google/t5-v1_1's
//! tokenizer.json: specials `<pad>` 0, `</s>` 1, `<unk>` 2; a 128-piece
//! Unigram vocab (`▁`, letters, digits, punctuation, 45 instruction words, 5
//! suffixes) with hand-set log-prob scores; normalizer NFKC + collapse of
//! repeated spaces (in place of T5's precompiled nmt_nfkc charsmap);
//! pre-tokenizer WhitespaceSplit + Metaspace(`▁`, always); post-processor
//! `$A </s>`; decoder Metaspace. Regenerate it with
//! `SGWAM_WRITE_ASSETS=1 cargo test --test kernels t5_tiny_tokenizer_asset`;
//! the same test fails if the committed file drifts from the code.

use std::path::Path;

use tokenizers::decoders::metaspace::Metaspace as MetaspaceDecoder;
use tokenizers::models::unigram::Unigram;
use tokenizers::normalizers::{Replace, Sequence as NormSeq, NFKC};
use tokenizers::pre_tokenizers::metaspace::{Metaspace, PrependScheme};
use tokenizers::pre_tokenizers::sequence::Sequence as PreSeq;
use tokenizers::pre_tokenizers::whitespace::WhitespaceSplit;
use tokenizers::processors::template::TemplateProcessing;
use tokenizers::{AddedToken, Tokenizer};

use super::T5Config;
use crate::bail;
use crate::error::{Error, Result};

/// Pieces in the tiny tokenizer (= the tiny preset's vocab_size).
pub const TINY_VOCAB: usize = 128;

/// The committed tiny tokenizer (the file `tiny_tokenizer_json()` writes).
pub const TINY_JSON: &str = include_str!("../../../assets/tiny/t5_tokenizer.json");

const WORDS: &[&str] = &[
    "the", "a", "an", "pick", "up", "put", "place", "it", "on", "in", "into", "to", "and", "of", "from", "red", "blue", "green", "yellow",
    "black", "white", "cube", "block", "cup", "bowl", "plate", "box", "drawer", "table", "open", "close", "push", "pull", "move", "grasp",
    "left", "right", "top", "bottom", "front", "back", "robot", "arm", "object", "then",
];
const SUFFIXES: &[&str] = &["ing", "ed", "er", "es", "ly"];
const PUNCT: &[&str] = &[".", ",", "!", "?", "'", "-", ":", ";", "(", ")", "/", "\""];

/// The tiny Unigram vocab: (piece, score), ids in order.
fn tiny_vocab() -> Vec<(String, f64)> {
    let mut v: Vec<(String, f64)> = vec![("<pad>".into(), 0.0), ("</s>".into(), 0.0), ("<unk>".into(), 0.0), ("▁".into(), -2.5)];
    for (i, w) in WORDS.iter().enumerate() {
        v.push((format!("▁{w}"), -3.0 - 0.01 * i as f64));
    }
    for (i, s) in SUFFIXES.iter().enumerate() {
        v.push((s.to_string(), -4.0 - 0.01 * i as f64));
    }
    for c in 'a'..='z' {
        v.push((c.to_string(), -5.0));
    }
    for c in '0'..='9' {
        v.push((c.to_string(), -6.0));
    }
    for p in PUNCT {
        v.push((p.to_string(), -6.5));
    }
    for c in 'A'..='Z' {
        v.push((c.to_string(), -7.0));
    }
    v
}

/// Builds the tiny tokenizer in code (see the module doc).
pub fn tiny_tokenizer() -> Result<Tokenizer> {
    let vocab = tiny_vocab();
    if vocab.len() != TINY_VOCAB {
        bail!(Weights, "tiny T5 tokenizer: {} pieces, expected {TINY_VOCAB}", vocab.len());
    }
    let mut seen = std::collections::HashSet::new();
    if let Some((dup, _)) = vocab.iter().find(|(p, _)| !seen.insert(p.as_str())) {
        bail!(Weights, "tiny T5 tokenizer: piece {dup:?} appears twice");
    }
    let tk = |e: tokenizers::Error| Error::Weights(format!("building the tiny T5 tokenizer: {e}"));
    let model = Unigram::from(vocab, Some(2), false).map_err(tk)?;
    let mut t = Tokenizer::new(model);
    let collapse = Replace::new(tokenizers::normalizers::replace::ReplacePattern::Regex(" {2,}".into()), " ").map_err(tk)?;
    t.with_normalizer(Some(NormSeq::new(vec![NFKC.into(), collapse.into()])));
    t.with_pre_tokenizer(Some(PreSeq::new(vec![WhitespaceSplit.into(), Metaspace::new('▁', PrependScheme::Always, true).into()])));
    let post = TemplateProcessing::builder()
        .try_single("$A </s>")
        .and_then(|b| b.try_pair("$A </s> $B </s>"))
        .map_err(|e| Error::Weights(format!("tiny T5 tokenizer template: {e}")))?
        .special_tokens(vec![("</s>", 1)])
        .build()
        .map_err(|e| Error::Weights(format!("tiny T5 tokenizer template: {e}")))?;
    t.with_post_processor(Some(post));
    t.with_decoder(Some(MetaspaceDecoder::new('▁', PrependScheme::Always, true)));
    t.add_special_tokens(&[AddedToken::from("<pad>", true), AddedToken::from("</s>", true), AddedToken::from("<unk>", true)]);
    Ok(t)
}

/// The tiny tokenizer as tokenizer.json text (what `assets/tiny/t5_tokenizer.json` holds).
pub fn tiny_tokenizer_json() -> Result<String> {
    let t = tiny_tokenizer()?;
    let mut s = t.to_string(true).map_err(|e| Error::Weights(format!("serializing the tiny T5 tokenizer: {e}")))?;
    s.push('\n');
    Ok(s)
}

/// A T5 tokenizer with the pipeline's padding / truncation.
pub struct T5Tokenizer {
    pub inner: Tokenizer,
    pub eos_id: i32,
    pub pad_id: i32,
    pub max_length: usize,
    vocab_size: usize,
}

impl T5Tokenizer {
    /// Wraps a tokenizer for `cfg` (ids must fit the embedding; EOS is `</s>` if the
    /// tokenizer has it, else the config's eos_token_id).
    pub fn new(inner: Tokenizer, cfg: &T5Config, origin: &str) -> Result<T5Tokenizer> {
        // The planner's tokenizer gives ids that index the T5 embedding without error but mean
        // nothing to it: told apart by Qwen's chat tokens (random-init bundles ship a byte-level
        // BPE for T5 too, so the model type cannot tell).
        if inner.token_to_id("<|im_start|>").is_some() || inner.token_to_id("<|image_pad|>").is_some() {
            bail!(Weights, "{origin}: has Qwen's chat tokens: this is the planner's tokenizer, not T5's");
        }
        let n = inner.get_vocab_size(true);
        if n > cfg.vocab_size {
            bail!(Weights, "{origin}: the tokenizer has {n} tokens, more than the T5 vocab_size {}", cfg.vocab_size);
        }
        let eos_id = inner.token_to_id("</s>").map(|x| x as i32).unwrap_or(cfg.eos_id());
        let pad_id = inner.token_to_id("<pad>").map(|x| x as i32).unwrap_or(cfg.pad_id());
        if cfg.max_length < 1 {
            bail!(Input, "{origin}: max_length must be ≥ 1 (room for EOS)");
        }
        Ok(T5Tokenizer { inner, eos_id, pad_id, max_length: cfg.max_length, vocab_size: cfg.vocab_size })
    }

    pub fn from_file(path: &Path, cfg: &T5Config) -> Result<T5Tokenizer> {
        let text = crate::io_limits::read_text_bounded(path, crate::io_limits::MAX_JSON_BYTES, "tokenizer file")?;
        let t: Tokenizer = text.parse().map_err(|e| Error::Weights(format!("{}: not a usable tokenizer.json: {e}", path.display())))?;
        Self::new(t, cfg, &path.display().to_string())
    }

    /// The committed tiny tokenizer for the tiny preset.
    pub fn tiny(cfg: &T5Config) -> Result<T5Tokenizer> {
        let t: Tokenizer = TINY_JSON.parse().map_err(|e| Error::Weights(format!("assets/tiny/t5_tokenizer.json: {e}")))?;
        Self::new(t, cfg, "assets/tiny/t5_tokenizer.json")
    }

    /// The text's piece ids, without EOS or padding. Texts longer than
    /// `limits::INSTRUCTION_BYTES` are refused before tokenizing.
    pub fn pieces(&self, text: &str) -> Result<Vec<i32>> {
        let max = crate::limits::INSTRUCTION_BYTES.get_usize()?;
        if text.len() > max {
            return Err(crate::limits::INSTRUCTION_BYTES.exceeded("T5 tokenizer input", text.len(), max));
        }
        let enc = self.inner.encode(text, false).map_err(|e| Error::Input(format!("tokenizing {text:?}: {e}")))?;
        let ids: Vec<i32> = enc.get_ids().iter().map(|&x| x as i32).collect();
        if let Some(&bad) = ids.iter().find(|&&x| x as usize >= self.vocab_size) {
            bail!(Input, "tokenizing {text:?}: id {bad} is outside the T5 vocab of {}", self.vocab_size);
        }
        Ok(ids)
    }

    /// (ids, mask) of length `max_length`: pieces truncated to `max_length − 1`, EOS, pads.
    pub fn encode(&self, text: &str) -> Result<(Vec<i32>, Vec<f32>)> {
        let mut ids = self.pieces(text)?;
        ids.truncate(self.max_length - 1);
        ids.push(self.eos_id);
        let n = ids.len();
        ids.resize(self.max_length, self.pad_id);
        let mask = (0..self.max_length).map(|i| if i < n { 1.0 } else { 0.0 }).collect();
        Ok((ids, mask))
    }
}
