//! Structure from motion through COLMAP: keypoints and matches go to
//! `scripts/colmap_sfm.py` (pycolmap, in the project's virtual environment) in a small
//! exchange format, and the reconstruction comes back as a COLMAP binary model.
//! See the script's docstring for the format.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::Command;

use serde::{Deserialize, Serialize};

use crate::camera::{Camera, COLMAP_PIXEL_OFFSET};
use crate::colmap::{read_binary_model, ColmapModel};
use crate::geometry::Pose;
use crate::{Error, Result};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SfmMode {
    /// Incremental SfM: poses and intrinsics are estimated.
    Incremental,
    /// Points triangulated at fixed, known poses and intrinsics.
    Triangulate,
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

#[derive(Clone, Debug, Deserialize)]
pub struct SfmSummary {
    pub ok: bool,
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

fn write_file(path: &Path, bytes: &[u8]) -> Result<()> {
    let mut f = std::fs::File::create(path).map_err(|e| Error::io(path, e))?;
    f.write_all(bytes).map_err(|e| Error::io(path, e))
}

/// Runs SfM in `work_dir` (created if needed) and returns the reconstruction and summary.
pub fn run_colmap(
    work_dir: &Path,
    mode: SfmMode,
    cameras: &[(u32, Camera, bool)],
    images: &[SfmImage<'_>],
    pairs: &[SfmPair],
    options: &SfmOptions,
) -> Result<(ColmapModel, SfmSummary)> {
    for sub in ["keypoints", "matches", "images"] {
        let d = work_dir.join(sub);
        std::fs::create_dir_all(&d).map_err(|e| Error::io(&d, e))?;
    }
    let mut json_images = Vec::new();
    for im in images {
        let file = format!("keypoints/{}.bin", im.image_id);
        let bytes: Vec<u8> = im
            .keypoints
            .iter()
            .flat_map(|&(x, y)| [(x as f64 + COLMAP_PIXEL_OFFSET) as f32, (y as f64 + COLMAP_PIXEL_OFFSET) as f32])
            .flat_map(f32::to_le_bytes)
            .collect();
        write_file(&work_dir.join(&file), &bytes)?;
        let pose = im.pose.map(|p| serde_json::json!({"qvec": p.qvec(), "tvec": p.tvec()}));
        json_images.push(serde_json::json!({
            "image_id": im.image_id, "name": im.name, "camera_id": im.camera_id,
            "keypoints": file, "num_keypoints": im.keypoints.len(), "cam_from_world": pose,
        }));
    }
    let mut json_pairs = Vec::new();
    for p in pairs {
        if p.matches.is_empty() {
            continue;
        }
        let file = format!("matches/{}_{}.bin", p.image_id1, p.image_id2);
        let bytes: Vec<u8> = p.matches.iter().flat_map(|&(a, b)| [a, b]).flat_map(u32::to_le_bytes).collect();
        write_file(&work_dir.join(&file), &bytes)?;
        json_pairs.push(serde_json::json!({"image_id1": p.image_id1, "image_id2": p.image_id2, "matches": file, "num_matches": p.matches.len()}));
    }
    let json_cameras: Vec<_> = cameras
        .iter()
        .map(|(id, c, prior)| {
            serde_json::json!({"camera_id": id, "model": c.model.name(), "width": c.width, "height": c.height, "params": c.params, "has_prior_focal_length": prior})
        })
        .collect();
    let input = serde_json::json!({
        "mode": mode, "database_path": "database.db", "output_path": "model", "image_path": "images",
        "cameras": json_cameras, "images": json_images, "pairs": json_pairs, "options": options,
    });
    write_file(&work_dir.join("sfm_input.json"), input.to_string().as_bytes())?;

    let (python, script) = locate_python_helper()?;
    let output = Command::new(&python)
        .arg(&script)
        .arg(work_dir)
        .output()
        .map_err(|e| Error::Invalid(format!("cannot run {} {}: {e}", python.display(), script.display())))?;
    let summary_path = work_dir.join("sfm_output.json");
    let summary: Option<SfmSummary> = std::fs::read_to_string(&summary_path).ok().and_then(|t| serde_json::from_str(&t).ok());
    match summary {
        Some(s) if s.ok && output.status.success() => {
            let model = read_binary_model(&work_dir.join("model"))?;
            Ok((model, s))
        }
        Some(s) => Err(Error::Invalid(format!("COLMAP: {}", s.error.unwrap_or_else(|| "failed without a message".into())))),
        None => {
            let stderr = String::from_utf8_lossy(&output.stderr);
            let tail: Vec<&str> = stderr.lines().rev().take(8).collect();
            Err(Error::Invalid(format!(
                "the SfM helper {} failed ({}) without a result; last lines:\n{}",
                script.display(),
                output.status,
                tail.into_iter().rev().collect::<Vec<_>>().join("\n")
            )))
        }
    }
}
