//! Reading upstream `config.json` files with errors that name the file and field.

use std::path::Path;

use serde::de::DeserializeOwned;

use crate::error::{Error, Result};

pub fn read_json(path: &Path) -> Result<serde_json::Value> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    serde_json::from_str(&text).map_err(|e| Error::Weights(format!("{}: invalid JSON: {e}", path.display())))
}

/// Deserializes `value` (or a sub-object of a config file) into `T`, naming the file on error.
pub fn parse<T: DeserializeOwned>(value: &serde_json::Value, what: &str) -> Result<T> {
    serde_json::from_value(value.clone()).map_err(|e| Error::Weights(format!("{what}: {e}")))
}
