//! The pose from the pooled correspondences: weighted RANSAC PnP (Eq. 6), with the focal
//! search when the focal is unknown, and the final pose with its inliers.

use nalgebra::Vector3;

use super::correspondences::Correspondence;
use super::LocalizerConfig;
use crate::camera::Camera;
use crate::estimators::{estimate_absolute_pose, focal_search_ranges, mean_reprojection_error, refine_pose_with, search_distortion, search_focal, RansacOptions, RansacReport, RefineOptions, RobustLoss, Scoring};
use crate::features::featuremetric::featuremetric_offset;
use crate::features::FeatureSet;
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
    let pixels: Vec<(f64, f64)> = inliers.iter().map(|&i| pool[i].pixel).collect();
    refine_final(camera, pool, &pixels, inliers, &estimate.model, ransac)
}

/// The final refinement from `start` of the `inliers` (indices into `pool`) at `pixels`
/// (one per inlier), with its Cauchy loss, and their mean reprojection error.
fn refine_final(camera: &Camera, pool: &[Correspondence], pixels: &[(f64, f64)], inliers: Vec<usize>, start: &Pose, ransac: &RansacOptions) -> FinalPose {
    let points: Vec<Vector3<f64>> = inliers.iter().map(|&i| pool[i].point).collect();
    let opts = RefineOptions { max_iterations: FINAL_REFINE_ITERATIONS, loss: RobustLoss::Cauchy(FINAL_CAUCHY_SCALE * ransac.max_error_px) };
    let pose = refine_pose_with(camera, pixels, &points, start, &opts);
    FinalPose { pose, mean_reprojection_error: mean_reprojection_error(camera, pixels, &points, &pose), inliers }
}

/// What a refinement on moved keypoints did: final inliers whose query keypoint moved,
/// and the median move in original pixels.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct KeypointMoves {
    pub moved: usize,
    pub median_shift_px: f64,
}

/// The final pose refined again from `final_pose`, on its inliers, with each inlier's
/// query keypoint moved by `shift` (original pixels; `None` or zero: it stays), with the
/// final refinement's loss. The inliers stay those of `final_pose`.
pub fn refine_moved_keypoints(camera: &Camera, pool: &[Correspondence], final_pose: &FinalPose, shift: impl Fn(&Correspondence) -> Option<(f64, f64)>, ransac: &RansacOptions) -> (FinalPose, KeypointMoves) {
    let mut shifts = Vec::new();
    let pixels: Vec<(f64, f64)> = final_pose
        .inliers
        .iter()
        .map(|&i| {
            let m = &pool[i];
            match shift(m) {
                Some((sx, sy)) if sx != 0.0 || sy != 0.0 => {
                    shifts.push(sx.hypot(sy));
                    (m.pixel.0 + sx, m.pixel.1 + sy)
                }
                _ => m.pixel,
            }
        })
        .collect();
    let moves = KeypointMoves { moved: shifts.len(), median_shift_px: if shifts.is_empty() { 0.0 } else { crate::evaluation::median(shifts) } };
    (refine_final(camera, pool, &pixels, final_pose.inliers.clone(), &final_pose.pose, ransac), moves)
}

/// The map's side of a featuremetric match: the map keypoint's descriptor, and where the
/// map sampled it relative to its 3D point, carried into the query's original pixels
/// ([`reference_offset_in_view`]).
#[derive(Clone, Copy, Debug)]
pub struct FeatureReference<'a> {
    pub descriptor: &'a [f32],
    pub sampled_offset_px: (f64, f64),
}

/// Featuremetric refinement of the final pose (after Lindenberger et al., ICCV 2021):
/// each inlier's query keypoint moves to where the query's descriptor patch agrees best
/// with its reference descriptor ([`featuremetric_offset`]; `query` are the query's
/// feature sets, `reference` gives the map keypoint's, `None` where there is none), less
/// the offset at which the map sampled that descriptor from its 3D point, and the pose
/// is refined again on the moved keypoints ([`refine_moved_keypoints`]). A keypoint
/// without a patch or a reference stays where it was.
pub fn featuremetric_pose<'a>(
    camera: &Camera,
    pool: &[Correspondence],
    final_pose: &FinalPose,
    query: &[FeatureSet],
    reference: impl Fn(&Correspondence) -> Option<FeatureReference<'a>>,
    ransac: &RansacOptions,
) -> (FinalPose, KeypointMoves) {
    let shift = |m: &Correspondence| {
        let set = &query[m.extractor];
        let (patch, r) = set.patch(m.query_keypoint).zip(reference(m))?;
        let ((dx, dy), _) = featuremetric_offset(patch, set.dim, r.descriptor)?;
        let scale = set.keypoints[m.query_keypoint].scale as f64;
        Some((dx as f64 * scale - r.sampled_offset_px.0, dy as f64 * scale - r.sampled_offset_px.1))
    };
    refine_moved_keypoints(camera, pool, final_pose, shift, ransac)
}

/// The final pose refined against each match's map keypoint ray (`map_residual` gives
/// the map keypoint's offset from its point's projection, carried into the query's
/// pixels: [`crate::features::featuremetric::pixel_offset_in_view`]; `None` where there
/// is none): each inlier's query keypoint moves by minus that offset, which is the
/// refinement against the point where the map keypoint's ray meets the point's depth
/// instead of the triangulated point.
///
/// Why: a detector fires at the same offset from a structure in views that see it
/// alike, so a keypoint's error repeats between a query and the map image it was matched
/// to. Triangulation averages a point's views, and what it leaves of a map keypoint (its
/// reprojection residual) is that view's part, which its matched query shares: on
/// strecha and the synthetic street the query keypoints' errors against the true
/// projections regress on the residual with a slope of 0.73-1.03 (docs/accuracy.md).
pub fn keypoint_ray_pose(camera: &Camera, pool: &[Correspondence], final_pose: &FinalPose, map_residual: impl Fn(&Correspondence) -> Option<(f64, f64)>, ransac: &RansacOptions) -> (FinalPose, KeypointMoves) {
    refine_moved_keypoints(camera, pool, final_pose, |m| map_residual(m).map(|(x, y)| (-x, -y)), ransac)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reduction_ratios_are_normalised_over_the_pooled_candidates() {
        let at = |candidate| Correspondence { pixel: (0.0, 0.0), point: Vector3::zeros(), point_id: 0, extractor: 0, query_keypoint: 0, map_keypoint: 0, candidate };
        let mu = reduction_ratios(&[at(0), at(1), at(2), at(1)], &[10.0, 5.0, 0.1], &[0, 1, 2]);
        assert_eq!(mu, vec![1.0, 0.5, MIN_MU, 0.5]);
        // Candidate 0, the best by S_R, was left out by clustering: candidate 1 sets the scale.
        let mu = reduction_ratios(&[at(1), at(2), at(1)], &[100.0, 5.0, 2.5], &[1, 2]);
        assert_eq!(mu, vec![1.0, 0.5, 1.0]);
    }

    /// Keypoints detected up to 1.3 original pixels (0.65 network pixels at scale 2) from
    /// where the map sees them, away from the image centre (a bias, like a wrong focal,
    /// that no number of keypoints averages out); each one's descriptor map changes linearly around it and shows the
    /// map's descriptor up to 0.3 pixels from the exact pixel, where the map sampled it
    /// (as R2D2 and DISK do with sub-pixel keypoints). The refinement finds the exact
    /// pixels and the pose moves to the true one; without the sampling offset it does not.
    #[test]
    fn the_featuremetric_pose_recovers_the_exact_keypoints() {
        use crate::estimators::synthetic::{cameras, scene};
        use crate::features::featuremetric::sample_patch;
        use crate::features::Keypoint;
        use rand::{Rng, SeedableRng};
        let camera = &cameras()[1];
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let s = scene(&mut rng, camera, 200, 0.0, 0.0);
        let (dim, scale) = (8, 2.0f32);
        let mut query = FeatureSet::new("r2d2", dim);
        let (mut pool, mut references) = (Vec::new(), Vec::new());
        for (k, (&exact, &point)) in s.pixels.iter().zip(&s.points).enumerate() {
            let (cx, cy) = (camera.width as f64 / 2.0, camera.height as f64 / 2.0);
            let detected = (exact.0 + 0.0025 * (exact.0 - cx) + rng.random_range(-0.3..0.3), exact.1 + 0.0025 * (exact.1 - cy) + rng.random_range(-0.3..0.3));
            let base: Vec<f32> = (0..dim).map(|_| rng.random_range(0.2..1.0)).collect();
            let gradients: Vec<(f32, f32)> = (0..dim).map(|_| (rng.random_range(-0.3..0.3), rng.random_range(-0.3..0.3))).collect();
            // The descriptor map in original pixels, relative to the exact pixel.
            let field = |x: f32, y: f32, out: &mut [f32]| {
                for (c, v) in out.iter_mut().enumerate() {
                    *v = base[c] + (x - exact.0 as f32) * gradients[c].0 + (y - exact.1 as f32) * gradients[c].1;
                }
            };
            // Patch samples are one network pixel (`scale` original pixels) apart.
            let (dx, dy) = (detected.0 as f32, detected.1 as f32);
            query.patches.extend(sample_patch(dim, 0.0, 0.0, |i, j, out| field(dx + i * scale, dy + j * scale, out)));
            query.keypoints.push(Keypoint { x: dx, y: dy, scale, score: 1.0, reliability: 1.0, repeatability: 1.0 });
            query.descriptors.extend(&base);
            // The map's descriptor was sampled a little away from its keypoint, and says where.
            let sampled = (rng.random_range(-0.3..0.3f32), rng.random_range(-0.3..0.3f32));
            let mut reference = vec![0f32; dim];
            field(exact.0 as f32 + sampled.0, exact.1 as f32 + sampled.1, &mut reference);
            references.push((reference, (sampled.0 as f64, sampled.1 as f64)));
            pool.push(Correspondence { pixel: detected, point, point_id: k as u32, extractor: 0, query_keypoint: k, map_keypoint: k, candidate: 0 });
        }
        let ransac = RansacOptions { max_error_px: 8.0, ..Default::default() };
        let pixels: Vec<(f64, f64)> = pool.iter().map(|m| m.pixel).collect();
        let before = refine_final(camera, &pool, &pixels, (0..pool.len()).collect(), &s.pose, &ransac);
        // The last correspondence has no reference: it stays where it was detected.
        let reference = |m: &Correspondence| {
            (m.map_keypoint + 1 < references.len()).then(|| FeatureReference { descriptor: references[m.map_keypoint].0.as_slice(), sampled_offset_px: references[m.map_keypoint].1 })
        };
        let (after, moves) = featuremetric_pose(camera, &pool, &before, std::slice::from_ref(&query), reference, &ransac);
        assert_eq!(moves.moved, pool.len() - 1);
        assert!((0.2..1.3).contains(&moves.median_shift_px), "{moves:?}");
        let (error_before, error_after) = (before.pose.position_error(&s.pose), after.pose.position_error(&s.pose));
        assert!(error_before > 1e-3, "the detection bias moves the pose: {error_before}");
        assert!(error_after < error_before / 20.0, "{error_before} -> {error_after}");
        assert!(after.mean_reprojection_error < 0.05 && before.mean_reprojection_error > 0.2, "{} -> {}", before.mean_reprojection_error, after.mean_reprojection_error);
        assert_eq!(after.inliers, before.inliers);
    }

    /// Keypoints detected with an error that repeats between views (a bias away from
    /// the image centre, like a lens the calibration missed, and a random part of each
    /// point's own, up to 0.3 px): the query's and its map image's, 5 cm apart. The map
    /// keypoints' residuals carried into the query take the error out, and the pose moves
    /// to the true one; with the residuals of another point's map keypoint it does not.
    #[test]
    fn the_keypoint_ray_pose_removes_an_error_the_map_keypoints_share() {
        use crate::estimators::synthetic::{cameras, scene};
        use crate::features::featuremetric::pixel_offset_in_view;
        use rand::{Rng, SeedableRng};
        let camera = &cameras()[1];
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let s = scene(&mut rng, camera, 200, 0.0, 0.0);
        let map_pose = Pose { rotation: s.pose.rotation, translation: s.pose.translation + Vector3::new(0.05, -0.03, 0.0) };
        let (cx, cy) = (camera.width as f64 / 2.0, camera.height as f64 / 2.0);
        let detect = |exact: (f64, f64), own: (f64, f64)| (exact.0 + 0.0025 * (exact.0 - cx) + own.0, exact.1 + 0.0025 * (exact.1 - cy) + own.1);
        let (mut pool, mut map_keypoints) = (Vec::new(), Vec::new());
        for (k, (&exact, &point)) in s.pixels.iter().zip(&s.points).enumerate() {
            let own = (rng.random_range(-0.3..0.3), rng.random_range(-0.3..0.3));
            let in_map = camera.project(&map_pose.transform(&point)).unwrap();
            map_keypoints.push(detect((in_map.x, in_map.y), own));
            pool.push(Correspondence { pixel: detect(exact, own), point, point_id: k as u32, extractor: 0, query_keypoint: k, map_keypoint: k, candidate: 0 });
        }
        let ransac = RansacOptions { max_error_px: 8.0, ..Default::default() };
        let pixels: Vec<(f64, f64)> = pool.iter().map(|m| m.pixel).collect();
        let before = refine_final(camera, &pool, &pixels, (0..pool.len()).collect(), &s.pose, &ransac);
        let residual_of = |k: usize, m: &Correspondence| pixel_offset_in_view(camera, &map_pose, map_keypoints[k], &m.point, camera, &before.pose);
        let (after, moves) = keypoint_ray_pose(camera, &pool, &before, |m| residual_of(m.map_keypoint, m), &ransac);
        assert_eq!(moves.moved, pool.len());
        let (error_before, error_after) = (before.pose.position_error(&s.pose), after.pose.position_error(&s.pose));
        assert!(error_before > 1e-3, "the repeated error moves the pose: {error_before}");
        assert!(error_after < error_before / 20.0, "{error_before} -> {error_after}");
        assert!(after.mean_reprojection_error < 0.05 && before.mean_reprojection_error > 0.1, "{} -> {}", before.mean_reprojection_error, after.mean_reprojection_error);
        // Another point's residual is no help: the random part does not repeat there.
        let (shuffled, _) = keypoint_ray_pose(camera, &pool, &before, |m| residual_of((m.map_keypoint + 1) % pool.len(), m), &ransac);
        assert!(shuffled.mean_reprojection_error > before.mean_reprojection_error, "{} against {}", shuffled.mean_reprojection_error, before.mean_reprojection_error);
    }
}
