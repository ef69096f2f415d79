//! The tokenizers random-init bundles ship: byte-level BPE vocabularies without merges (every
//! byte one token) plus special tokens at fixed ids, in the `tokenizer.json` format the
//! `tokenizers` crate reads, for the planner (Qwen3.5's split pattern) and T5 (EOS appended).

use serde_json::{json, Value};

/// GPT-2 byte → printable char map (`bytes_to_unicode`), as byte-level BPE vocabularies spell bytes.
fn byte_chars() -> Vec<char> {
    let mut bs: Vec<u32> = (b'!' as u32..=b'~' as u32).chain(0xA1..=0xAC).chain(0xAE..=0xFF).collect();
    let mut cs = bs.clone();
    let mut n = 0;
    for b in 0..256u32 {
        if !bs.contains(&b) {
            bs.push(b);
            cs.push(256 + n);
            n += 1;
        }
    }
    let mut out = vec!['\0'; 256];
    for (b, c) in bs.iter().zip(cs) {
        out[*b as usize] = char::from_u32(c).unwrap();
    }
    out
}

/// A byte-level BPE `tokenizer.json` without merges (every byte one token) plus special tokens
/// at fixed ids: what random-init bundles ship. `byte_offset` is the id of byte 0.
/// `split_regex`: the Qwen3.5 pre-tokenizer pattern (or none). `eos`: appended by the
/// post-processor (T5 style).
pub fn byte_level_tokenizer(specials: &[(&str, u32)], byte_offset: u32, split_regex: Option<&str>, eos: Option<(&str, u32)>) -> Value {
    let chars = byte_chars();
    let mut vocab = serde_json::Map::new();
    for (b, c) in chars.iter().enumerate() {
        vocab.insert(c.to_string(), json!(byte_offset + b as u32));
    }
    for (s, id) in specials {
        vocab.insert(s.to_string(), json!(id));
    }
    let added: Vec<Value> = specials
        .iter()
        .map(|(s, id)| json!({"id": id, "content": s, "single_word": false, "lstrip": false, "rstrip": false, "normalized": false, "special": true}))
        .collect();
    let byte_level = json!({"type": "ByteLevel", "add_prefix_space": false, "trim_offsets": false, "use_regex": split_regex.is_none()});
    let pre = match split_regex {
        Some(re) => json!({"type": "Sequence", "pretokenizers": [
            {"type": "Split", "pattern": {"Regex": re}, "behavior": "Isolated", "invert": false},
            byte_level
        ]}),
        None => byte_level.clone(),
    };
    let post = match eos {
        Some((tok, id)) => json!({
            "type": "TemplateProcessing",
            "single": [{"Sequence": {"id": "A", "type_id": 0}}, {"SpecialToken": {"id": tok, "type_id": 0}}],
            "pair": [{"Sequence": {"id": "A", "type_id": 0}}, {"SpecialToken": {"id": tok, "type_id": 0}},
                     {"Sequence": {"id": "B", "type_id": 0}}, {"SpecialToken": {"id": tok, "type_id": 0}}],
            "special_tokens": {tok: {"id": tok, "ids": [id], "tokens": [tok]}}
        }),
        None => json!({"type": "ByteLevel", "add_prefix_space": false, "trim_offsets": false, "use_regex": false}),
    };
    json!({
        "version": "1.0",
        "truncation": null,
        "padding": null,
        "added_tokens": added,
        "normalizer": {"type": "NFC"},
        "pre_tokenizer": pre,
        "post_processor": post,
        "decoder": {"type": "ByteLevel", "add_prefix_space": false, "trim_offsets": false, "use_regex": false},
        "model": {
            "type": "BPE", "dropout": null, "unk_token": null, "continuing_subword_prefix": null, "end_of_word_suffix": null,
            "fuse_unk": false, "byte_fallback": false, "ignore_merges": false, "vocab": vocab, "merges": []
        }
    })
}

/// The Qwen3.5 pre-tokenizer split pattern (SPEC §2).
pub const QWEN3_5_SPLIT: &str =
    r"(?i:'s|'t|'re|'ve|'m|'ll|'d)|[^\r\n\p{L}\p{N}]?[\p{L}\p{M}]+|\p{N}| ?[^\s\p{L}\p{M}\p{N}]+[\r\n]*|\s*[\r\n]+|\s+(?!\S)|\s+";
