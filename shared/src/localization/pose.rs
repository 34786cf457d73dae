//! The pose from the pooled correspondences: weighted RANSAC PnP (Eq. 6), with the focal
//! search when the focal is unknown, and the final pose with its inliers.

use nalgebra::Vector3;

use super::correspondences::Correspondence;
use super::LocalizerConfig;
use crate::camera::Camera;
use crate::estimators::{estimate_absolute_pose, focal_search_ranges, mean_reprojection_error, refine_pose_with, search_distortion, search_focal, RansacOptions, RansacReport, RefineOptions, RobustLoss, Scoring};
use crate::geometry::Pose;

/// Smallest reduction ratio mu of weighted RANSAC: no match's threshold shrinks below
/// this fraction of e_t.
const MIN_MU: f64 = 0.05;

/// mu of Eq. 6 per correspondence: its candidate's S_R (`weights`, per candidate)
/// normalised by the best S_R among the candidates whose correspondences are pooled
/// (`used`: a candidate that clustering or the filters left out sets no scale), clamped to
/// [`MIN_MU`, 1].
pub fn reduction_ratios(pool: &[Correspondence], weights: &[f64], used: &[usize]) -> Vec<f64> {
    let best = used.iter().map(|&c| weights[c]).fold(0.0, f64::max).max(1e-9);
    pool.iter().map(|m| (weights[m.candidate] / best).clamp(MIN_MU, 1.0)).collect()
}

/// The pose of the pooled RANSAC, and the camera it was found with when the focal search
/// moved the focal.
pub struct PoseEstimate {
    pub result: RansacReport<Pose>,
    pub estimated_camera: Option<Camera>,
}

/// RANSAC PnP on the pool (Eq. 6 with `mu`, else Eq. 5), then the intrinsics search:
/// for a camera that is not known, the focal from the guess and then the radial
/// distortion; for a known one, a focal refinement within `focal_tolerance` when that is
/// above 0 (see [`focal_search_ranges`]). `None` when RANSAC finds no pose.
pub fn estimate_pose(camera: &Camera, pool: &[Correspondence], mu: Option<Vec<f64>>, camera_known: bool, ransac: &RansacOptions, config: &LocalizerConfig) -> Option<PoseEstimate> {
    let scoring = mu.map(Scoring::Weighted).unwrap_or(Scoring::Inliers);
    let (pixels, points): (Vec<(f64, f64)>, Vec<Vector3<f64>>) = pool.iter().map(|m| (m.pixel, m.point)).unzip();
    let first = estimate_absolute_pose(camera, &pixels, &points, ransac, &scoring)?;
    let ranges = focal_search_ranges(camera_known, config.estimate_unknown_focal, config.focal_tolerance);
    let (mut estimated_camera, mut result) = search_focal(camera, &pixels, &points, first, &ranges, ransac, &scoring, config.min_inliers);
    if !camera_known && config.estimate_unknown_distortion {
        let current = estimated_camera.clone().unwrap_or_else(|| camera.clone());
        let (with_distortion, r) = search_distortion(&current, &pixels, &points, result, ransac, &scoring, config.min_inliers);
        result = r;
        estimated_camera = with_distortion.or(estimated_camera);
    }
    Some(PoseEstimate { result, estimated_camera })
}

/// The final pose, its inliers (indices into the pool) and their mean reprojection error.
pub struct FinalPose {
    pub pose: Pose,
    pub inliers: Vec<usize>,
    pub mean_reprojection_error: f64,
}

/// The final refinement's Cauchy loss scale, as a fraction of the RANSAC threshold e_t:
/// an inlier's residual is anything below e_t, and least squares lets the inliers far
/// from their point pull the pose; the Cauchy loss gives them less weight. COLMAP's
/// `estimate_and_refine_absolute_pose` refines with a Cauchy loss of 1 px against its
/// 12 px threshold.
pub const FINAL_CAUCHY_SCALE: f64 = 0.125;
/// Levenberg-Marquardt iterations of the final refinement (it stops on convergence).
const FINAL_REFINE_ITERATIONS: usize = 100;

/// The final pose: the pooled RANSAC's, refined on its inliers with a Cauchy loss of
/// [`FINAL_CAUCHY_SCALE`] x e_t (`ransac.max_error_px`), with the inliers and their mean
/// reprojection error.
pub fn final_pose(camera: &Camera, pool: &[Correspondence], estimate: &RansacReport<Pose>, ransac: &RansacOptions) -> FinalPose {
    let inliers: Vec<usize> = (0..pool.len()).filter(|&i| estimate.inliers[i]).collect();
    let (pixels, points): (Vec<(f64, f64)>, Vec<Vector3<f64>>) = inliers.iter().map(|&i| (pool[i].pixel, pool[i].point)).unzip();
    let opts = RefineOptions { max_iterations: FINAL_REFINE_ITERATIONS, loss: RobustLoss::Cauchy(FINAL_CAUCHY_SCALE * ransac.max_error_px) };
    let pose = refine_pose_with(camera, &pixels, &points, &estimate.model, &opts);
    FinalPose { pose, mean_reprojection_error: mean_reprojection_error(camera, &pixels, &points, &pose), inliers }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reduction_ratios_are_normalised_over_the_pooled_candidates() {
        let at = |candidate| Correspondence { pixel: (0.0, 0.0), point: Vector3::zeros(), point_id: 0, extractor: 0, query_keypoint: 0, candidate };
        let mu = reduction_ratios(&[at(0), at(1), at(2), at(1)], &[10.0, 5.0, 0.1], &[0, 1, 2]);
        assert_eq!(mu, vec![1.0, 0.5, MIN_MU, 0.5]);
        // Candidate 0, the best by S_R, was left out by clustering: candidate 1 sets the scale.
        let mu = reduction_ratios(&[at(1), at(2), at(1)], &[100.0, 5.0, 2.5], &[1, 2]);
        assert_eq!(mu, vec![1.0, 0.5, 1.0]);
    }
}
