//! Where the tests find `../shared` (the models and data beside the checkout):
//! `SEMLOC_SHARED_DIR`, else `../shared` from the repository root. Included by the test
//! support of both the `shared` crate and this one, so that there is one definition.

use std::path::{Path, PathBuf};

pub fn shared_dir() -> PathBuf {
    if let Some(p) = std::env::var_os("SEMLOC_SHARED_DIR") {
        return PathBuf::from(p);
    }
    // Both crates that include this file sit one folder below the repository root.
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared");
    assert!(p.join("models/models.toml").is_file(), "../shared/models/models.toml not found beside the checkout ({}); set SEMLOC_SHARED_DIR", p.display());
    p.canonicalize().expect("../shared is readable")
}
