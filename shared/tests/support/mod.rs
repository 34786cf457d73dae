//! Test support: paths to ../shared, temporary model directories, and small ONNX graphs
//! built in the test (there are no SuperPoint or global-descriptor weights to be had here).
#![allow(dead_code)]

pub mod onnx;

use std::path::PathBuf;

#[path = "../../../tests/src/shared_dir.rs"]
mod shared_dir;
pub use shared_dir::shared_dir;

pub fn models_dir() -> PathBuf {
    shared_dir().join("models")
}

/// The catalog of `models/` plus XFeat.
pub fn xfeat_models_dir() -> PathBuf {
    shared_dir().join("models-xfeat")
}

/// The catalog of `models-xfeat/` plus ALIKED in two sizes.
pub fn aliked_models_dir() -> PathBuf {
    shared_dir().join("models-aliked")
}

/// The project's models directory (`scripts/setup.sh` writes it): the ALIKED catalog with
/// its graphs rewritten by `scripts/aliked_sparse_head.py`.
pub fn project_models_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../target/models")
}

pub fn sacre_coeur_images() -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(shared_dir().join("data/sacre_coeur"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "jpg"))
        .collect();
    v.sort();
    v
}

pub fn cityscapes_images() -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(shared_dir().join("data/cityscapes_frankfurt"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    v.sort();
    v
}

/// A fresh temporary folder, removed when dropped.
pub fn temp_dir(tag: &str) -> tempfile::TempDir {
    tempfile::Builder::new().prefix(&format!("semloc-{tag}-")).tempdir().expect("a temporary folder")
}

/// Writes a models directory holding `graph` as `file` with a one-entry manifest.
pub fn model_dir_with(tag: &str, file: &str, bytes: &[u8], manifest_entry: &str) -> tempfile::TempDir {
    let dir = temp_dir(tag);
    std::fs::write(dir.path().join(file), bytes).unwrap();
    let sha = shared::model_runtime::sha256_hex(bytes);
    let manifest = format!("[[model]]\nfile = \"{file}\"\nsha256 = \"{sha}\"\n{manifest_entry}\n");
    std::fs::write(dir.path().join("models.toml"), manifest).unwrap();
    dir
}
