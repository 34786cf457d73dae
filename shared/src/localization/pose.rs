//! The pose from the pooled correspondences: weighted RANSAC PnP (Eq. 6) with the focal
//! search when the focal is unknown, then the final checks: depth consistency
//! verification (DCV, Eqs. 3-4) and the inlier count.

use nalgebra::Vector3;

use super::correspondences::Correspondence;
use super::stages::adaptive_ordinal_cost;
use super::LocalizerConfig;
use crate::camera::Camera;
use crate::depth::DepthMap;
use crate::estimators::{estimate_absolute_pose, focal_search_ranges, mean_reprojection_error, refine_pose, search_focal, RansacOptions, RansacReport, Scoring};
use crate::geometry::Pose;

/// Smallest reduction ratio mu of weighted RANSAC: no match's threshold shrinks below
/// this fraction of e_t.
const MIN_MU: f64 = 0.05;
/// Levenberg-Marquardt iterations of the refinement after DCV.
const DCV_REFINE_ITERATIONS: usize = 50;

/// mu of Eq. 6 per correspondence: its candidate's S_R normalised by `best_weight`,
/// clamped to [`MIN_MU`, 1].
pub fn reduction_ratios(pool: &[Correspondence], weights: &[f64], best_weight: f64) -> Vec<f64> {
    pool.iter().map(|m| (weights[m.candidate] / best_weight).clamp(MIN_MU, 1.0)).collect()
}

/// The pose of the pooled RANSAC, and the camera it was found with when the focal search
/// moved the focal.
pub struct PoseEstimate {
    pub result: RansacReport<Pose>,
    pub estimated_camera: Option<Camera>,
}

/// RANSAC PnP on the pool (Eq. 6 with `mu`, else Eq. 5), then the focal search: for a
/// focal that is not known, a search from the guess; for a known one, a refinement within
/// `focal_tolerance` (see [`focal_search_ranges`]). `None` when RANSAC finds no pose.
pub fn estimate_pose(camera: &Camera, pool: &[Correspondence], mu: Option<Vec<f64>>, focal_known: bool, ransac: &RansacOptions, config: &LocalizerConfig) -> Option<PoseEstimate> {
    let scoring = mu.map(Scoring::Weighted).unwrap_or(Scoring::Inliers);
    let (pixels, points): (Vec<(f64, f64)>, Vec<Vector3<f64>>) = pool.iter().map(|m| (m.pixel, m.point)).unzip();
    let first = estimate_absolute_pose(camera, &pixels, &points, ransac, &scoring)?;
    let ranges = focal_search_ranges(focal_known, config.estimate_unknown_focal, config.focal_tolerance);
    let (estimated_camera, result) = search_focal(camera, &pixels, &points, first, &ranges, ransac, &scoring, config.min_inliers);
    Some(PoseEstimate { result, estimated_camera })
}

/// What DCV did.
#[derive(Clone, Debug, Default)]
pub struct DepthCheck {
    /// Inliers whose normalised adaptive ordinal cost exceeds the threshold.
    pub removed: usize,
    /// The removal was kept: the remaining inliers, refined, reproject better.
    pub accepted: bool,
    /// Per inlier (index into the pool): its cost and whether it is within the threshold.
    pub costs: Vec<(usize, f64, bool)>,
}

/// The final pose, its inliers (indices into the pool) and their mean reprojection error.
pub struct FinalPose {
    pub pose: Pose,
    pub inliers: Vec<usize>,
    pub mean_reprojection_error: f64,
    /// `None` when DCV did not run (no depth map, or too few inliers).
    pub depth_check: Option<DepthCheck>,
}

/// The final checks on the RANSAC pose: DCV with the predicted `depth` (Eq. 3's estimated
/// depths against the network's, by the adaptive ordinal cost of Eq. 4), keeping the
/// removal only when the refined pose fits the remaining inliers better.
pub fn final_checks(camera: &Camera, pool: &[Correspondence], estimate: &RansacReport<Pose>, depth: Option<&DepthMap>, config: &LocalizerConfig) -> FinalPose {
    let pixels: Vec<(f64, f64)> = pool.iter().map(|m| m.pixel).collect();
    let points: Vec<Vector3<f64>> = pool.iter().map(|m| m.point).collect();
    let subset = |idx: &[usize]| -> (Vec<(f64, f64)>, Vec<Vector3<f64>>) { idx.iter().map(|&i| (pixels[i], points[i])).unzip() };
    let mut inliers: Vec<usize> = (0..pool.len()).filter(|&i| estimate.inliers[i]).collect();
    let mut pose = estimate.model;
    let (ip, ipts) = subset(&inliers);
    let mut error = mean_reprojection_error(camera, &ip, &ipts, &pose);
    let Some(depth) = depth.filter(|_| inliers.len() > config.min_inliers) else {
        return FinalPose { pose, inliers, mean_reprojection_error: error, depth_check: None };
    };
    let edv: Vec<f64> = inliers.iter().map(|&i| pose.transform(&points[i]).z).collect();
    let pdv: Vec<f64> = inliers.iter().map(|&i| depth.depth_at(pixels[i].0 as f32, pixels[i].1 as f32) as f64).collect();
    let cost = adaptive_ordinal_cost(&edv, &pdv);
    let keep: Vec<usize> = inliers.iter().zip(&cost).filter(|(_, &c)| c <= config.dcv_threshold).map(|(&i, _)| i).collect();
    let mut check = DepthCheck { removed: inliers.len() - keep.len(), accepted: false, costs: inliers.iter().zip(&cost).map(|(&i, &c)| (i, c, c <= config.dcv_threshold)).collect() };
    if check.removed > 0 && keep.len() >= config.min_inliers {
        let (kp, kpts) = subset(&keep);
        let refined = refine_pose(camera, &kp, &kpts, &pose, DCV_REFINE_ITERATIONS);
        let new_error = mean_reprojection_error(camera, &kp, &kpts, &refined);
        // The paper's safeguard: keep the removal only if the remaining inliers fit better.
        if new_error < error {
            (pose, error, check.accepted) = (refined, new_error, true);
        }
    }
    if check.accepted {
        inliers = keep;
    }
    FinalPose { pose, inliers, mean_reprojection_error: error, depth_check: Some(check) }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimators::synthetic::{cameras, random_pose};
    use rand::{Rng, SeedableRng};

    #[test]
    fn reduction_ratios_are_the_normalised_weights_within_bounds() {
        let at = |candidate| Correspondence { pixel: (0.0, 0.0), point: Vector3::zeros(), point_id: 0, extractor: 0, query_keypoint: 0, candidate };
        let mu = reduction_ratios(&[at(0), at(1), at(2), at(1)], &[10.0, 5.0, 0.1], 10.0);
        assert_eq!(mu, vec![1.0, 0.5, MIN_MU, 0.5]);
    }

    /// 200 exact matches at integer pixels (so that the depth map is read exactly there);
    /// the network's depth is a monotone function of the true depth, except at 10 matches
    /// whose points are far while the network sees them near.
    #[test]
    fn dcv_flags_exactly_the_matches_whose_depth_order_is_wrong() {
        let camera = &cameras()[1];
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        let pose = random_pose(&mut rng);
        let (w, h) = (camera.width as usize, camera.height as usize);
        let mut depth_values = vec![1.0f32; w * h];
        let (mut pool, mut planted) = (Vec::new(), Vec::new());
        for k in 0..200 {
            let (x, y) = (10 + 4 * (k % 40), 10 + 11 * (k / 40));
            let wrong = k % 20 == 7;
            let depth = if wrong { rng.random_range(11.5..12.0) } else { rng.random_range(2.0..11.0) };
            let n = camera.unproject(x as f64, y as f64);
            let point = pose.inverse().transform(&(Vector3::new(n.x, n.y, 1.0) * depth));
            depth_values[y * w + x] = if wrong { 2.0f32.sqrt() } else { (depth as f32).sqrt() };
            let pixel = camera.project(&pose.transform(&point)).map(|p| (p.x, p.y)).unwrap();
            pool.push(Correspondence { pixel, point, point_id: k as u32, extractor: 0, query_keypoint: k, candidate: 0 });
            if wrong {
                planted.push(k);
            }
        }
        let mut map = vec![w as f32, h as f32, 1.0, 1.0];
        map.extend(depth_values);
        let depth = DepthMap::from_f32s(&map).unwrap();
        let estimate = RansacReport { model: pose, inliers: vec![true; pool.len()], num_inliers: pool.len(), score: pool.len() as f64, iterations: 1 };
        let checked = final_checks(camera, &pool, &estimate, Some(&depth), &LocalizerConfig::default());
        let dcv = checked.depth_check.expect("DCV ran");
        let flagged: Vec<usize> = dcv.costs.iter().filter(|(_, _, ok)| !ok).map(|&(i, _, _)| i).collect();
        assert_eq!(flagged, planted);
        assert_eq!(dcv.removed, planted.len());
        // Without a depth map the pose and its inliers are RANSAC's.
        let unchecked = final_checks(camera, &pool, &estimate, None, &LocalizerConfig::default());
        assert!(unchecked.depth_check.is_none() && unchecked.inliers.len() == pool.len());
    }
}
