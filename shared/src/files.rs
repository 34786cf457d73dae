//! Small file helpers shared by the stages: line-oriented text records, and the folders
//! searched for the project's own files (the Python environment, scripts).

use std::path::{Path, PathBuf};

use crate::{Error, Result};

/// The whitespace-separated fields of each line of a text file, with 1-based line
/// numbers; blank lines and `#` comments are skipped.
pub fn read_records(path: &Path) -> Result<Vec<(usize, Vec<String>)>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    Ok(text
        .lines()
        .enumerate()
        .filter_map(|(i, line)| {
            let line = line.split('#').next().unwrap_or("").trim();
            (!line.is_empty()).then(|| (i + 1, line.split_whitespace().map(str::to_string).collect()))
        })
        .collect())
}

/// Writes `bytes` to `path` through a temporary file beside it, renamed into place when
/// complete, so that readers never see a partial file and an old one survives a failure.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = crate::bundle::temporary_path_for(path);
    let written = std::fs::write(&tmp, bytes).map_err(|e| Error::io(&tmp, e));
    let result = written.and_then(|_| std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e)));
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// Folders that may hold the project checkout: those above the executable, above the
/// working directory, and above the source tree this crate was built from.
pub fn search_roots() -> Vec<PathBuf> {
    let mut roots: Vec<PathBuf> = Vec::new();
    if let Ok(exe) = std::env::current_exe() {
        roots.extend(exe.ancestors().skip(1).map(Path::to_path_buf));
    }
    if let Ok(cwd) = std::env::current_dir() {
        roots.extend(cwd.ancestors().map(Path::to_path_buf));
    }
    roots.extend(Path::new(env!("CARGO_MANIFEST_DIR")).ancestors().map(Path::to_path_buf));
    roots
}
