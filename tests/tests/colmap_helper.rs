//! The Python helper scripts' own checks: the pycolmap helper on its synthetic scene
//! (every SfM mode, id and track round trips, failure messages),
//! `scripts/test_colmap_sfm.py`; the survey check's pose refit on synthetic cameras and
//! a bundle's pixel convention, `scripts/test_survey_consistency.py`; the COLMAP SIFT
//! peer on six strecha photos, a reused database giving a fresh run's poses,
//! `scripts/test_colmap_sift_peer.py`.

use std::path::Path;
use std::process::Command;

fn run_check_script(script: &str) {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let python = root.join(".venv/bin/python");
    assert!(python.is_file(), "{} missing: run scripts/setup.sh", python.display());
    let o = Command::new(&python).arg(root.join("scripts").join(script)).output().unwrap();
    assert!(o.status.success(), "{}\n{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
}

#[test]
fn colmap_helper_script_passes_its_synthetic_checks() {
    run_check_script("test_colmap_sfm.py");
}

#[test]
fn survey_consistency_script_passes_its_synthetic_checks() {
    run_check_script("test_survey_consistency.py");
}

#[test]
fn colmap_sift_peer_script_passes_its_checks() {
    run_check_script("test_colmap_sift_peer.py");
}
