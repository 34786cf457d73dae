//! Structure from motion through COLMAP: keypoints and matches go to
//! `scripts/colmap_sfm.py` (pycolmap, in the project's virtual environment) in a small
//! exchange format (`SfmInput`, typed here), and the reconstruction comes back as a
//! COLMAP binary model with a summary ([`SfmSummary`]). See the script's docstring for
//! the format. The script's progress lines reach the caller as it prints them.

use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use serde::{Deserialize, Serialize};

use crate::camera::{Camera, COLMAP_PIXEL_OFFSET};
use crate::colmap::{read_binary_model, ColmapModel};
use crate::geometry::Pose;
use crate::{Error, Result};

/// The prefix of the helper's own progress lines (the rest of its output is pycolmap's).
pub const HELPER_LINE_PREFIX: &str = "colmap_sfm: ";
/// Where mode `extend` finds the model it continues, inside the work folder.
const EXISTING_MODEL_DIR: &str = "existing";
/// Lines of the helper's output quoted when it fails without a result.
const FAILURE_TAIL_LINES: usize = 8;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SfmMode {
    /// Incremental SfM: poses and intrinsics are estimated.
    Incremental,
    /// Global SfM (GLOMAP): rotation averaging, then global positioning of cameras and
    /// points, then bundle adjustment; poses and intrinsics are estimated.
    Global,
    /// Hierarchical SfM: overlapping clusters of the scene graph, each reconstructed
    /// incrementally, merged into one model.
    Hierarchical,
    /// Points triangulated at fixed, known poses and intrinsics.
    Triangulate,
    /// An existing reconstruction continued with new images, its poses and cameras held
    /// fixed (`mapper update`).
    Extend,
}

/// How a map of images without known poses is reconstructed (`mapper build --sfm`).
/// The bundle records the helper's mode it ran ([`SfmMode`]), not this.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
pub enum SfmMethod {
    /// COLMAP's incremental mapper: one image at a time, bundle adjustment as it grows.
    #[default]
    Incremental,
    /// Global SfM (GLOMAP in COLMAP): every pose at once from the verified pairs.
    Global,
    /// The scene graph cut into overlapping clusters, each reconstructed incrementally.
    Hierarchical,
}

impl SfmMethod {
    /// The helper's mode for this method.
    pub fn mode(self) -> SfmMode {
        match self {
            SfmMethod::Incremental => SfmMode::Incremental,
            SfmMethod::Global => SfmMode::Global,
            SfmMethod::Hierarchical => SfmMode::Hierarchical,
        }
    }
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SfmOptions {
    pub min_num_matches: usize,
    pub refine_focal_length: bool,
    pub refine_extra_params: bool,
    pub max_reprojection_error: f64,
    pub num_threads: i64,
    pub seed: u64,
    pub min_model_size: usize,
    pub multiple_models: bool,
}

impl Default for SfmOptions {
    fn default() -> Self {
        SfmOptions {
            min_num_matches: 15,
            refine_focal_length: true,
            refine_extra_params: true,
            max_reprojection_error: 4.0,
            num_threads: -1,
            seed: 0,
            min_model_size: 3,
            multiple_models: false,
        }
    }
}

/// One camera of the SfM problem; with a prior focal length COLMAP trusts its focal.
#[derive(Clone, Debug, PartialEq)]
pub struct SfmCamera {
    pub camera_id: u32,
    pub camera: Camera,
    pub has_prior_focal_length: bool,
}

/// One image of the SfM problem: its keypoints (all extractors concatenated, toolkit
/// pixel convention) and, for triangulation, its known pose.
pub struct SfmImage<'a> {
    pub image_id: u32,
    pub name: &'a str,
    pub camera_id: u32,
    pub keypoints: Vec<(f32, f32)>,
    pub pose: Option<Pose>,
}

pub struct SfmPair {
    pub image_id1: u32,
    pub image_id2: u32,
    /// (keypoint index in image 1, keypoint index in image 2), into the concatenated keypoints.
    pub matches: Vec<(u32, u32)>,
}

/// `sfm_input.json`.
#[derive(Serialize)]
struct SfmInput<'a> {
    /// Echoed in the output, so that a result left by another run is never taken for this one's.
    run_id: &'a str,
    mode: SfmMode,
    #[serde(skip_serializing_if = "Option::is_none")]
    existing_model: Option<&'static str>,
    database_path: &'static str,
    output_path: &'static str,
    image_path: &'static str,
    cameras: Vec<CameraEntry<'a>>,
    images: Vec<ImageEntry<'a>>,
    pairs: Vec<PairEntry>,
    options: &'a SfmOptions,
}

#[derive(Serialize)]
struct CameraEntry<'a> {
    camera_id: u32,
    model: &'static str,
    width: u32,
    height: u32,
    params: &'a [f64],
    has_prior_focal_length: bool,
}

#[derive(Serialize)]
struct ImageEntry<'a> {
    image_id: u32,
    name: &'a str,
    camera_id: u32,
    keypoints: String,
    num_keypoints: usize,
    cam_from_world: Option<PoseEntry>,
}

#[derive(Serialize)]
struct PoseEntry {
    qvec: [f64; 4],
    tvec: [f64; 3],
}

#[derive(Serialize)]
struct PairEntry {
    image_id1: u32,
    image_id2: u32,
    matches: String,
    num_matches: usize,
}

/// `sfm_output.json`.
#[derive(Clone, Debug, Deserialize)]
pub struct SfmSummary {
    pub ok: bool,
    #[serde(default)]
    pub run_id: Option<String>,
    #[serde(default)]
    pub error: Option<String>,
    #[serde(default)]
    pub registered_images: usize,
    #[serde(default, rename = "num_points3D")]
    pub num_points3d: usize,
    #[serde(default)]
    pub verified_pairs: usize,
    #[serde(default)]
    pub mean_reprojection_error: f64,
    #[serde(default)]
    pub pycolmap_version: Option<String>,
    /// The check of every camera after SfM from scratch (None at known poses).
    #[serde(default)]
    pub camera_audit: Option<CameraAudit>,
}

/// What the camera audit after SfM from scratch found (colmap_sfm.py's
/// `audit_cameras`): each camera's pose against a pose estimated afresh from its
/// correspondences with the rest of the model.
#[derive(Clone, Debug, Default, Deserialize, serde::Serialize)]
pub struct CameraAudit {
    pub checked: usize,
    /// Cameras that disagreed with the model, taken out and registered again.
    pub reregistered: Vec<ReRegisteredCamera>,
    /// Cameras that disagreed and could not be placed again: left out of the model.
    pub dropped: Vec<String>,
    /// Cameras with too few correspondences to be checked (kept as SfM placed them).
    pub weak: Vec<String>,
    pub seconds: f64,
}

#[derive(Clone, Debug, Deserialize, serde::Serialize)]
pub struct ReRegisteredCamera {
    pub name: String,
    /// How far the camera moved, in the model's units.
    pub moved: f64,
}

/// The Python interpreter of the project's virtual environment and the SfM script,
/// found beside the executable or the working directory (SEMLOC_PYTHON overrides).
pub fn locate_python_helper() -> Result<(PathBuf, PathBuf)> {
    let script = crate::files::search_roots()
        .iter()
        .map(|r| r.join("scripts/colmap_sfm.py"))
        .find(|p| p.is_file())
        .ok_or_else(|| Error::Invalid("scripts/colmap_sfm.py not found beside the mapper; run it from the project checkout".into()))?;
    let python = match std::env::var_os("SEMLOC_PYTHON") {
        Some(p) => PathBuf::from(p),
        None => {
            let root = script.parent().and_then(Path::parent).unwrap_or(Path::new("."));
            let p = root.join(".venv/bin/python");
            if !p.is_file() {
                return Err(Error::Invalid(format!("{} is missing: run scripts/setup.sh to create the Python environment with pycolmap", p.display())));
            }
            p
        }
    };
    Ok((python, script))
}

/// An id no other run shares: the process and the time.
fn new_run_id() -> String {
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0);
    format!("{}-{nanos}", std::process::id())
}

/// Writes the keypoint and match files and `sfm_input.json` into `work_dir`.
#[allow(clippy::too_many_arguments)]
fn write_input(work_dir: &Path, run_id: &str, mode: SfmMode, existing: Option<&ColmapModel>, cameras: &[SfmCamera], images: &[SfmImage<'_>], pairs: &[SfmPair], options: &SfmOptions) -> Result<()> {
    for sub in ["keypoints", "matches", "images"] {
        let d = work_dir.join(sub);
        std::fs::create_dir_all(&d).map_err(|e| Error::io(&d, e))?;
    }
    let mut image_entries = Vec::new();
    for im in images {
        let file = format!("keypoints/{}.bin", im.image_id);
        let xy: Vec<f32> = im.keypoints.iter().flat_map(|&(x, y)| [(x as f64 + COLMAP_PIXEL_OFFSET) as f32, (y as f64 + COLMAP_PIXEL_OFFSET) as f32]).collect();
        crate::files::write_atomically(&work_dir.join(&file), &crate::blob::to_bytes(&xy))?;
        let cam_from_world = im.pose.map(|p| PoseEntry { qvec: p.qvec(), tvec: p.tvec() });
        image_entries.push(ImageEntry { image_id: im.image_id, name: im.name, camera_id: im.camera_id, keypoints: file, num_keypoints: im.keypoints.len(), cam_from_world });
    }
    let mut pair_entries = Vec::new();
    for p in pairs.iter().filter(|p| !p.matches.is_empty()) {
        let file = format!("matches/{}_{}.bin", p.image_id1, p.image_id2);
        let ids: Vec<u32> = p.matches.iter().flat_map(|&(a, b)| [a, b]).collect();
        crate::files::write_atomically(&work_dir.join(&file), &crate::blob::to_bytes(&ids))?;
        pair_entries.push(PairEntry { image_id1: p.image_id1, image_id2: p.image_id2, matches: file, num_matches: p.matches.len() });
    }
    let camera_entries = cameras
        .iter()
        .map(|c| CameraEntry {
            camera_id: c.camera_id,
            model: c.camera.model.name(),
            width: c.camera.width,
            height: c.camera.height,
            params: &c.camera.params,
            has_prior_focal_length: c.has_prior_focal_length,
        })
        .collect();
    let existing_model = match existing {
        Some(model) => {
            let dir = work_dir.join(EXISTING_MODEL_DIR);
            model.write_text(&dir)?;
            Some(EXISTING_MODEL_DIR)
        }
        None => None,
    };
    let input = SfmInput {
        run_id,
        mode,
        existing_model,
        database_path: "database.db",
        output_path: "model",
        image_path: "images",
        cameras: camera_entries,
        images: image_entries,
        pairs: pair_entries,
        options,
    };
    let json = serde_json::to_vec(&input).map_err(|e| Error::Invalid(format!("cannot encode the SfM input: {e}")))?;
    crate::files::write_atomically(&work_dir.join("sfm_input.json"), &json)
}

/// Runs the helper on `work_dir`, handing each line it prints to `on_line` as it comes;
/// returns its exit status and its last lines.
fn run_helper(work_dir: &Path, on_line: &mut dyn FnMut(&str)) -> Result<(std::process::ExitStatus, Vec<String>)> {
    let (python, script) = locate_python_helper()?;
    let cannot_run = |e: std::io::Error| Error::Invalid(format!("cannot run {} {}: {e}", python.display(), script.display()));
    let mut child = Command::new(&python)
        .arg(&script)
        .arg(work_dir)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(cannot_run)?;
    let mut tail: Vec<String> = Vec::new();
    if let Some(stderr) = child.stderr.take() {
        for line in std::io::BufReader::new(stderr).lines().map_while(std::result::Result::ok) {
            on_line(&line);
            tail.push(line);
            if tail.len() > FAILURE_TAIL_LINES {
                tail.remove(0);
            }
        }
    }
    let status = child.wait().map_err(cannot_run)?;
    Ok((status, tail))
}

/// Runs SfM in `work_dir` (created if needed) and returns the reconstruction and summary.
/// Mode [`SfmMode::Extend`] continues `existing` (image ids and keypoint indices as in
/// `images`), which the other modes do not take.
/// `on_line` receives the helper's output lines while it runs (its own progress lines
/// start with [`HELPER_LINE_PREFIX`]).
#[allow(clippy::too_many_arguments)]
pub fn run_colmap(
    work_dir: &Path,
    mode: SfmMode,
    existing: Option<&ColmapModel>,
    cameras: &[SfmCamera],
    images: &[SfmImage<'_>],
    pairs: &[SfmPair],
    options: &SfmOptions,
    on_line: &mut dyn FnMut(&str),
) -> Result<(ColmapModel, SfmSummary)> {
    std::fs::create_dir_all(work_dir).map_err(|e| Error::io(work_dir, e))?;
    // A result left in a reused work folder must never be read as this run's.
    let summary_path = work_dir.join("sfm_output.json");
    match std::fs::remove_file(&summary_path) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => return Err(Error::io(&summary_path, e)),
        _ => {}
    }
    if (mode == SfmMode::Extend) != existing.is_some() {
        return Err(Error::Invalid("SfM mode extend, and only it, continues an existing model".into()));
    }
    let run_id = new_run_id();
    write_input(work_dir, &run_id, mode, existing, cameras, images, pairs, options)?;
    let (status, tail) = run_helper(work_dir, on_line)?;
    let summary: Option<SfmSummary> = std::fs::read_to_string(&summary_path)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .filter(|s: &SfmSummary| s.run_id.as_deref() == Some(run_id.as_str()));
    match summary {
        Some(s) if s.ok && status.success() => Ok((read_binary_model(&work_dir.join("model"))?, s)),
        Some(s) => Err(Error::Invalid(format!("COLMAP: {}", s.error.unwrap_or_else(|| "failed without a message".into())))),
        None => Err(Error::Invalid(format!(
            "the SfM helper failed ({status}) without a result of this run; last lines:\n{}",
            tail.join("\n")
        ))),
    }
}
