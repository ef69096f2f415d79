//! One error type for the whole engine. Every variant names *what* is wrong
//! and *where* (a tensor, a file, a node), so a robot log line is actionable.

use std::fmt;

#[derive(Debug)]
pub enum Error {
    /// A tensor has the wrong shape, rank or dtype for where it is used.
    Shape(String),
    /// A weight file, bundle or checkpoint is malformed or incomplete.
    Weights(String),
    /// Bad user input: an observation, a CLI argument, a golden file.
    Input(String),
    /// No usable GPU adapter, a lost device, a limit exceeded.
    Device(String),
    /// Non-finite values where finite ones are required.
    NonFinite(String),
    Io {
        path: String,
        source: std::io::Error,
    },
    /// A backend or op combination that is not implemented.
    Unsupported(String),
}

pub type Result<T> = std::result::Result<T, Error>;

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Error::Shape(m) => write!(f, "shape error: {m}"),
            Error::Weights(m) => write!(f, "weights error: {m}"),
            Error::Input(m) => write!(f, "input error: {m}"),
            Error::Device(m) => write!(f, "device error: {m}"),
            Error::NonFinite(m) => write!(f, "non-finite values: {m}"),
            Error::Io { path, source } => write!(f, "i/o error on {path}: {source}"),
            Error::Unsupported(m) => write!(f, "unsupported: {m}"),
        }
    }
}

impl std::error::Error for Error {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            Error::Io { source, .. } => Some(source),
            _ => None,
        }
    }
}

impl Error {
    pub fn io(path: impl AsRef<std::path::Path>, source: std::io::Error) -> Self {
        Error::Io { path: path.as_ref().display().to_string(), source }
    }
}

/// `bail!(Shape, "...")` returns an error of that variant with a formatted message.
#[macro_export]
macro_rules! bail {
    ($kind:ident, $($arg:tt)*) => {
        return Err($crate::error::Error::$kind(format!($($arg)*)))
    };
}
