//! Qwen3.5, the SG-WAM planner: tokenizer, prompt, image preprocessing.
pub mod preprocess;
pub mod prompt;
pub mod tokenizer;
