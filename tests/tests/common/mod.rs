//! Helpers for the end-to-end tests: the built binaries, ../shared, temporary folders.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// A binary of the workspace, built by `scripts/test.sh` before the tests run.
pub fn binary(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    // target/<profile>/deps/<test> -> target/<profile>/<name>
    let p = exe.parent().and_then(Path::parent).expect("target folder").join(name);
    assert!(p.is_file(), "{} is not built; run scripts/test.sh (it builds the workspace first)", p.display());
    p
}

pub fn run(name: &str, args: &[&str]) -> Output {
    Command::new(binary(name)).args(args).output().expect("run binary")
}

pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

pub fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

pub fn shared_dir() -> PathBuf {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared");
    assert!(p.join("models/models.toml").is_file(), "../shared not found beside the checkout ({})", p.display());
    p.canonicalize().unwrap()
}

pub fn sacre_coeur() -> PathBuf {
    shared_dir().join("data/sacre_coeur")
}

pub fn models() -> PathBuf {
    shared_dir().join("models")
}

pub struct TempDir(pub PathBuf);

impl TempDir {
    pub fn new(tag: &str) -> Self {
        use std::sync::atomic::{AtomicUsize, Ordering};
        static N: AtomicUsize = AtomicUsize::new(0);
        let p = std::env::temp_dir().join(format!("semloc-e2e-{tag}-{}-{}", std::process::id(), N.fetch_add(1, Ordering::SeqCst)));
        let _ = std::fs::remove_dir_all(&p);
        std::fs::create_dir_all(&p).unwrap();
        TempDir(p)
    }
    pub fn path(&self) -> &Path {
        &self.0
    }
    pub fn join(&self, p: &str) -> PathBuf {
        self.0.join(p)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

pub fn s(p: &Path) -> &str {
    p.to_str().expect("utf-8 path")
}

/// `mapper inspect --json` of a bundle.
pub fn inspect(bundle: &Path) -> serde_json::Value {
    let o = run("mapper", &["inspect", s(bundle), "--json"]);
    assert!(o.status.success(), "inspect failed: {}", stderr(&o));
    serde_json::from_slice(&o.stdout).expect("inspect prints JSON")
}

/// Generates the synthetic scene into `dir` (seeded, deterministic).
pub fn synthetic_scene(dir: &Path, extra: &[&str]) {
    let mut args = vec!["--out", s(dir)];
    args.extend_from_slice(extra);
    let o = run("make-scene", &args);
    assert!(o.status.success(), "make-scene failed: {}", stderr(&o));
}
