//! Test support: paths to ../shared, temporary model directories, and small ONNX graphs
//! built in the test (there are no SuperPoint or global-descriptor weights to be had here).
#![allow(dead_code)]

pub mod onnx;

use std::path::{Path, PathBuf};

/// `../shared` beside the checkout (override with SEMLOC_SHARED_DIR).
pub fn shared_dir() -> PathBuf {
    if let Some(p) = std::env::var_os("SEMLOC_SHARED_DIR") {
        return PathBuf::from(p);
    }
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared");
    assert!(p.join("models/models.toml").is_file(), "../shared/models/models.toml not found beside the checkout ({})", p.display());
    p.canonicalize().unwrap()
}

pub fn models_dir() -> PathBuf {
    shared_dir().join("models")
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

/// A fresh temporary directory, removed when dropped.
pub struct TempDir(pub PathBuf);

impl TempDir {
    pub fn new(tag: &str) -> Self {
        use std::sync::atomic::{AtomicUsize, Ordering};
        static N: AtomicUsize = AtomicUsize::new(0);
        let p = std::env::temp_dir().join(format!("semloc-{tag}-{}-{}", std::process::id(), N.fetch_add(1, Ordering::SeqCst)));
        std::fs::create_dir_all(&p).unwrap();
        TempDir(p)
    }
    pub fn path(&self) -> &Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Writes a models directory holding `graph` as `file` with a one-entry manifest.
pub fn model_dir_with(tag: &str, file: &str, bytes: &[u8], manifest_entry: &str) -> TempDir {
    let dir = TempDir::new(tag);
    std::fs::write(dir.path().join(file), bytes).unwrap();
    let sha = shared::model_runtime::sha256_hex(bytes);
    let manifest = format!("[[model]]\nfile = \"{file}\"\nsha256 = \"{sha}\"\n{manifest_entry}\n");
    std::fs::write(dir.path().join("models.toml"), manifest).unwrap();
    dir
}
