//! The pycolmap helper script on its own synthetic scene (every SfM mode, id and track
//! round trips, failure messages): `scripts/test_colmap_sfm.py`.

use std::path::Path;
use std::process::Command;

#[test]
fn colmap_helper_script_passes_its_synthetic_checks() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let python = root.join(".venv/bin/python");
    assert!(python.is_file(), "{} missing: run scripts/setup.sh", python.display());
    let o = Command::new(&python).arg(root.join("scripts/test_colmap_sfm.py")).output().unwrap();
    assert!(o.status.success(), "{}\n{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
}
