//! Every script in `scripts/` parses: bash runs a script command by command, so a quoting
//! mistake near its end (as `strecha.sh --timing` had: an apostrophe inside `${...:-...}`
//! in double quotes) only shows after an hour of work; `bash -n` and Python's compiler
//! find it at once.

use std::path::Path;
use std::process::Command;

#[test]
fn every_script_parses() {
    let scripts = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scripts");
    let mut checked = 0;
    let mut entries: Vec<_> = std::fs::read_dir(&scripts).unwrap().map(|e| e.unwrap().path()).collect();
    entries.sort();
    for path in entries {
        let check = match path.extension().and_then(|e| e.to_str()) {
            Some("sh") => Command::new("bash").arg("-n").arg(&path).output(),
            // Compiled to memory only: no __pycache__ left in the checkout.
            Some("py") => Command::new("python3").args(["-c", "import sys; compile(open(sys.argv[1]).read(), sys.argv[1], 'exec')"]).arg(&path).output(),
            _ => continue,
        }
        .expect("bash and python3 run");
        assert!(check.status.success(), "{} does not parse:\n{}", path.display(), String::from_utf8_lossy(&check.stderr));
        checked += 1;
    }
    assert!(checked >= 10, "only {checked} scripts found in {}", scripts.display());
}
