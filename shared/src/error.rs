//! The library's error type. Every variant names the file or model it is about, so
//! that the binaries can print one clear message and exit non-zero.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("cannot read image {path}: {reason}")]
    ImageRead { path: PathBuf, reason: String },

    /// The I/O error is part of the message, not a separate cause, so that it is said once.
    #[error("{path}: {error}")]
    Io { path: PathBuf, error: std::io::Error },

    #[error("model manifest {path}: {reason}")]
    Manifest { path: PathBuf, reason: String },

    #[error("model '{name}' ({path}): sha256 is {actual} but the manifest says {expected}; the file is not the model the manifest describes (re-copy it, or fix the manifest's sha256)")]
    ModelHash { name: String, path: PathBuf, expected: String, actual: String },

    #[error("model '{name}' ({path}): {reason}")]
    ModelContract { name: String, path: PathBuf, reason: String },

    #[error("ONNX Runtime library not found ({reason}). Run scripts/setup.sh to create .venv with onnxruntime, or set SEMLOC_ORT_LIB to the path of libonnxruntime.so")]
    RuntimeMissing { reason: String },

    #[error("ONNX Runtime library {path} was found but cannot be loaded: {reason}. Run scripts/setup.sh to reinstall it, or set SEMLOC_ORT_LIB to a working libonnxruntime.so")]
    RuntimeLoad { path: PathBuf, reason: String },

    #[error("map bundle {path} is damaged: {place}: {reason}; build it again with `mapper build`")]
    Bundle { path: PathBuf, place: String, reason: String },

    #[error("network-output cache {path}: {reason} (delete the file to start afresh)")]
    Cache { path: PathBuf, reason: String },

    #[error("ONNX Runtime error in model '{name}': {reason}")]
    Runtime { name: String, reason: String },

    #[error("unknown extractor '{name}'; available: {available}")]
    UnknownExtractor { name: String, available: String },

    #[error("{0}")]
    Invalid(String),
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    /// This error under what was being done when it happened (`doing: error`), as the
    /// tools print a cause under its context.
    pub fn context(self, doing: &str) -> Self {
        Error::Invalid(format!("{doing}: {self}"))
    }

    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io { path: path.into(), error: source }
    }
}
