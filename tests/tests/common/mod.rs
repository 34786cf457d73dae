//! Helpers for the end-to-end tests: the built binaries, ../shared, temporary folders.
#![allow(dead_code)]

pub use integration_tests::shared_dir;

pub mod server;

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

pub fn sacre_coeur() -> PathBuf {
    shared_dir().join("data/sacre_coeur")
}

pub fn models() -> PathBuf {
    shared_dir().join("models")
}

/// The same catalog plus XFeat (the fast profile's extractor).
#[allow(dead_code)] // not every test crate that includes this module uses it
pub fn xfeat_models() -> PathBuf {
    shared_dir().join("models-xfeat")
}

/// The project's models directory (`scripts/setup.sh` writes it): the catalog of
/// `../shared/models-aliked` with its ALIKED graphs rewritten (the standard profile's).
#[allow(dead_code)]
pub fn project_models() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../target/models")
}

/// The workspace's root folder (scripts/, .venv/).
pub fn project_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("the workspace root").to_path_buf()
}

/// The project's Python (`scripts/setup.sh` creates `.venv`).
pub fn project_python() -> PathBuf {
    let python = project_root().join(".venv/bin/python");
    assert!(python.is_file(), "{} missing: run scripts/setup.sh", python.display());
    python
}

/// Copies of the photos of `photos` with the GPS fixes of `fixes` in their EXIF, written
/// by Pillow (`scripts/geotag.py`; `origin`: the fixes are east and north metres from it)
/// into `out`.
pub fn geotag(photos: &Path, out: &Path, fixes: &Path, origin: Option<&str>) {
    let mut command = Command::new(project_python());
    command.arg(project_root().join("scripts/geotag.py")).args([s(photos), s(out), "--fixes", s(fixes)]);
    if let Some(origin) = origin {
        // `=`: a southern or western origin starts with a minus sign.
        command.arg(format!("--origin={origin}"));
    }
    let o = command.output().expect("run .venv/bin/python (scripts/setup.sh)");
    assert!(o.status.success(), "geotag.py: {}", stderr(&o));
}

/// A fresh temporary folder, removed when dropped.
pub fn temp_dir(tag: &str) -> tempfile::TempDir {
    tempfile::Builder::new().prefix(&format!("semloc-e2e-{tag}-")).tempdir().expect("a temporary folder")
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
