//! Reconstruction through the pycolmap bridge: incremental SfM, triangulation at the
//! surveyed poses of every image, or an existing reconstruction continued with new images.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::{DescribedImage, KeypointLayout};
use crate::camera::{Camera, IntrinsicsSource};
use crate::colmap::ColmapModel;
use crate::geometry::Pose;
use crate::matching::Match;
use crate::sfm::{run_colmap, SfmCamera, SfmImage, SfmMethod, SfmMode, SfmOptions, SfmPair, SfmSummary};
use crate::{Error, Result};

/// What a reconstruction starts from.
#[derive(Clone, Copy)]
pub enum SfmStart<'a> {
    /// Nothing: SfM by this method estimates every pose.
    Scratch(SfmMethod),
    /// Every image's pose, given: points are triangulated at them.
    KnownPoses(&'a KnownPoses),
    /// An existing reconstruction of the first images (image ids are indices + 1, keypoint
    /// indices as in the images' features), continued with the others; its poses and
    /// cameras are held fixed. The others are registered by SfM, or, with `new_poses`
    /// (surveyed poses of the new images, in the map's frame), placed at them as given.
    Existing { model: &'a ColmapModel, new_poses: Option<&'a KnownPoses> },
}

/// Poses given by the user (world-to-camera), and the file they came from.
pub struct KnownPoses {
    pub file: PathBuf,
    pub poses: BTreeMap<String, Pose>,
}

/// The cameras of the map: images with the same camera (model, size and parameters)
/// share one, numbered from 1 in the order of the images.
#[derive(Clone, Debug, PartialEq)]
pub struct MapCameras {
    pub cameras: Vec<SfmCamera>,
    /// The camera id of each image.
    pub of_image: Vec<u32>,
}

pub fn group_cameras(images: &[DescribedImage]) -> MapCameras {
    let mut cameras: Vec<SfmCamera> = Vec::new();
    let mut of_image = Vec::with_capacity(images.len());
    for im in images {
        let id = match cameras.iter().find(|c| c.camera == im.camera) {
            Some(c) => c.camera_id,
            None => {
                let camera_id = cameras.len() as u32 + 1;
                // A focal from a file or EXIF is a prior COLMAP may trust; the default guess is not.
                cameras.push(SfmCamera { camera_id, camera: im.camera.clone(), has_prior_focal_length: im.intrinsics_source != IntrinsicsSource::Default });
                camera_id
            }
        };
        of_image.push(id);
    }
    MapCameras { cameras, of_image }
}

/// What COLMAP made of the images.
pub struct Reconstruction {
    pub mode: SfmMode,
    pub cameras: MapCameras,
    pub model: ColmapModel,
    pub summary: SfmSummary,
}

impl Reconstruction {
    /// The map's cameras: as COLMAP refined them, the others as given.
    pub fn refined_cameras(&self) -> BTreeMap<u32, Camera> {
        let mut out: BTreeMap<u32, Camera> = self.cameras.cameras.iter().map(|c| (c.camera_id, c.camera.clone())).collect();
        out.extend(self.model.cameras.iter().map(|(id, c)| (*id, c.clone())));
        out
    }
}

/// Runs COLMAP in `work_dir` on the images (image ids are indices + 1) and the matched
/// pairs, from `start`: incremental SfM, triangulation at known poses, or an existing
/// model continued. SfM refines
/// the focal lengths and distortion when some camera is a guess (EXIF or the default
/// focal; COLMAP's bundle adjustment refines all cameras or none), or when
/// `refine_given_intrinsics` asks for it; cameras that all come from the user's
/// intrinsics file are held as given. `on_line` gets the bridge's progress lines.
pub fn reconstruct(
    images: &[DescribedImage],
    pairs: &[(usize, usize)],
    matches: &[Vec<Vec<Match>>],
    start: SfmStart<'_>,
    refine_given_intrinsics: bool,
    work_dir: &Path,
    on_line: &mut dyn FnMut(&str),
) -> Result<Reconstruction> {
    let layout = KeypointLayout::new(images.iter().map(|im| im.features.iter().map(|f| f.len()).collect()).collect());
    let cameras = group_cameras(images);
    let (mode, known_poses, existing) = match start {
        SfmStart::Scratch(method) => (method.mode(), None, None),
        SfmStart::KnownPoses(k) => (SfmMode::Triangulate, Some(k), None),
        SfmStart::Existing { model, new_poses } => (SfmMode::Extend, new_poses, Some(existing_with_cameras(model, &cameras)?)),
    };
    if let Some(model) = existing.as_ref().filter(|m| m.images.len() == images.len()) {
        // Nothing new to register (an update that only removes images): the model is the map.
        let errors: Vec<f64> = model.points.values().map(|p| p.error).collect();
        let summary = SfmSummary {
            ok: true,
            run_id: None,
            error: None,
            registered_images: model.images.len(),
            num_points3d: model.points.len(),
            verified_pairs: 0,
            mean_reprojection_error: errors.iter().sum::<f64>() / errors.len().max(1) as f64,
            pycolmap_version: None,
            camera_audit: None,
        };
        return Ok(Reconstruction { mode, cameras, model: model.clone(), summary });
    }
    let mut sfm_images = Vec::with_capacity(images.len());
    for (i, im) in images.iter().enumerate() {
        // Continuing a map at known poses, the map's own images are at the map's poses.
        let in_existing = existing.as_ref().and_then(|m| m.images.get(&(i as u32 + 1)));
        let pose = match (known_poses, in_existing) {
            (Some(_), Some(old)) => Some(old.pose),
            (Some(k), None) => Some(*k.poses.get(&im.name).ok_or_else(|| Error::Invalid(format!("{} has no line in the poses file {}", im.name, k.file.display())))?),
            (None, _) => None,
        };
        sfm_images.push(SfmImage {
            image_id: i as u32 + 1,
            name: &im.name,
            camera_id: cameras.of_image[i],
            keypoints: im.features.iter().flat_map(|s| s.keypoints.iter().map(|k| (k.x, k.y))).collect(),
            pose,
        });
    }
    let sfm_pairs: Vec<SfmPair> = pairs
        .iter()
        .zip(matches)
        .map(|(&(i, j), per_extractor)| SfmPair {
            image_id1: i as u32 + 1,
            image_id2: j as u32 + 1,
            matches: per_extractor
                .iter()
                .enumerate()
                .flat_map(|(x, ms)| ms.iter().map(move |m| (x, m)))
                .map(|(x, m)| (layout.index(i, x, m.query as usize) as u32, layout.index(j, x, m.train as usize) as u32))
                .collect(),
        })
        .collect();
    // A calibrated camera given by the user is used as given: refining it is for guesses.
    // (On the synthetic street, SfM moved a given focal of 576 px to 732/764 px and bent
    // the reconstruction by up to 36 deg between neighbouring cameras.)
    // (Continuing a map, the helper holds the map's cameras fixed whatever this says.)
    let guessed = images.iter().any(|im| im.intrinsics_source != IntrinsicsSource::File);
    let refine = known_poses.is_none() && (guessed || refine_given_intrinsics);
    let options = SfmOptions { num_threads: rayon::current_num_threads() as i64, refine_focal_length: refine, refine_extra_params: refine, ..Default::default() };
    let (model, summary) = run_colmap(work_dir, mode, existing.as_ref(), &cameras.cameras, &sfm_images, &sfm_pairs, &options, on_line)?;
    if model.images.is_empty() || model.points.is_empty() {
        return Err(Error::Invalid("nothing was reconstructed (no registered image or no 3D point)".into()));
    }
    Ok(Reconstruction { mode, cameras, model, summary })
}

/// The existing model with the camera ids of `cameras` (the grouping of this run, which
/// numbers cameras in the order of its images): each image's camera is the one its image
/// of this run has, and must be the same camera.
fn existing_with_cameras(model: &ColmapModel, cameras: &MapCameras) -> Result<ColmapModel> {
    let mut out = model.clone();
    out.cameras.clear();
    for (id, im) in out.images.iter_mut() {
        let index = (*id as usize).checked_sub(1).filter(|&i| i < cameras.of_image.len()).ok_or_else(|| Error::Invalid(format!("the existing model has image id {id}, beyond this run's images")))?;
        let camera_id = cameras.of_image[index];
        let camera = &cameras.cameras[camera_id as usize - 1].camera;
        if model.cameras.get(&im.camera_id) != Some(camera) {
            return Err(Error::Invalid(format!("image {} has another camera in the existing model than in this run", im.name)));
        }
        im.camera_id = camera_id;
        out.cameras.insert(camera_id, camera.clone());
    }
    Ok(out)
}
