//! Intrinsics search for PnP: the focal scale (then the radial distortion) whose pose,
//! refined on the inliers, reprojects them best, then RANSAC again with that camera, in
//! rounds. Queries without known intrinsics get their focal and one radial coefficient
//! found this way; a focal known only approximately may be refined within a tolerance.

use nalgebra::Vector3;

use super::{estimate_absolute_pose, mean_reprojection_error, refine_pose, RansacOptions, RansacReport, Scoring};
use crate::camera::Camera;
use crate::geometry::Pose;

/// The first search of an unknown focal, as factors of the guess (1.2 x the longest side).
pub const UNKNOWN_FOCAL_RANGE: (f64, f64) = (0.5, 2.0);
/// Searches of an unknown focal in all (the first included); the later ones look within
/// this factor either way of the estimate, from the pose and inliers that RANSAC found
/// with it. So the focal may end up at 2 x 1.15^2 = 2.6 x the guess: sacre_coeur's
/// telephoto views have about 2.2 x, and the first search stopped at its edge of 2 x.
/// It also corrects a first search made from a poor pose (the pose RANSAC found with the
/// guessed focal). On the sacre_coeur leave-one-out with the focal unknown, one search
/// localized 5/10, the misses' focals 8-12 % off the reference reconstruction's; with
/// the rounds every focal is within 3 % of it and all 10 are inside (2 % of the scene
/// scale, 2 deg).
pub const UNKNOWN_FOCAL_ROUNDS: usize = 3;
pub const UNKNOWN_FOCAL_REFINE: f64 = 1.15;
/// The search minimises the inliers' reprojection error; RANSAC with the focal found is a
/// guard against a search gone wrong, which loses many inliers. A focal that fits better
/// may trade a boundary inlier or two: on one sacre_coeur fold (known intrinsics) the
/// refined focal kept 947 of 948 inliers, and refusing it for that left the pose 2.4 % of
/// the scene scale off.
pub const FOCAL_SEARCH_MAX_INLIER_LOSS: f64 = 0.01;
/// A search that moves the focal by less than this (log factor, about 0.5 %) ends the rounds.
pub const UNKNOWN_FOCAL_SETTLED: f64 = 0.005;

/// The focal scale in [lo, hi] whose pose, refined on the inliers, reprojects them best:
/// 25 log-spaced factors, then 13 around the best at a sixth of the step.
pub fn search_focal_factor(camera: &Camera, pixels: &[(f64, f64)], points: &[Vector3<f64>], pose: &Pose, lo: f64, hi: f64) -> f64 {
    let fit = |factor: f64| {
        let cam = camera.with_focal_scale(factor);
        let p = refine_pose(&cam, pixels, points, pose, 30);
        mean_reprojection_error(&cam, pixels, points, &p)
    };
    let best = |factors: Vec<f64>| factors.into_iter().map(|f| (fit(f), f)).min_by(|a, b| a.0.total_cmp(&b.0)).map(|(_, f)| f).unwrap_or(1.0);
    let step = (hi / lo).ln() / 24.0;
    let coarse = best((0..=24).map(|k| lo * (step * k as f64).exp()).collect());
    best((-6..=6).map(|k| (coarse * (step / 6.0 * k as f64).exp()).clamp(lo, hi)).collect())
}

/// The focal search of localization: for each range in turn, the focal factor (of the
/// current camera) whose pose best reprojects the current inliers, then RANSAC again
/// with that camera, kept while it keeps its inliers (within
/// [`FOCAL_SEARCH_MAX_INLIER_LOSS`]). Stops when a search
/// moves the focal by less than [`UNKNOWN_FOCAL_SETTLED`]. Returns the camera found (none
/// if no search was kept) and the RANSAC result that goes with it.
#[allow(clippy::too_many_arguments)]
pub fn search_focal(
    camera: &Camera,
    pixels: &[(f64, f64)],
    points: &[Vector3<f64>],
    mut result: RansacReport<Pose>,
    ranges: &[(f64, f64)],
    opts: &RansacOptions,
    scoring: &Scoring,
    min_inliers: usize,
) -> (Option<Camera>, RansacReport<Pose>) {
    let mut estimated: Option<Camera> = None;
    for &(lo, hi) in ranges {
        if result.num_inliers < min_inliers {
            break;
        }
        let current = estimated.as_ref().unwrap_or(camera);
        let (ip, ipts): (Vec<(f64, f64)>, Vec<Vector3<f64>>) =
            result.inliers.iter().zip(pixels.iter().zip(points)).filter(|(&inlier, _)| inlier).map(|(_, (&px, &pt))| (px, pt)).unzip();
        let factor = search_focal_factor(current, &ip, &ipts, &result.model, lo, hi);
        let cam = current.with_focal_scale(factor);
        match estimate_absolute_pose(&cam, pixels, points, opts, scoring) {
            Some(r) if r.num_inliers as f64 >= (1.0 - FOCAL_SEARCH_MAX_INLIER_LOSS) * result.num_inliers as f64 => {
                result = r;
                estimated = Some(cam);
            }
            _ => break,
        }
        if factor.ln().abs() < UNKNOWN_FOCAL_SETTLED {
            break;
        }
    }
    (estimated, result)
}

/// The search ranges (factors of the current focal, one per round): for an unknown focal
/// a wide first search then narrower ones; for a known focal one within `tolerance`
/// (none when 0).
pub fn focal_search_ranges(focal_known: bool, estimate_unknown: bool, tolerance: f64) -> Vec<(f64, f64)> {
    if !focal_known && estimate_unknown {
        std::iter::once(UNKNOWN_FOCAL_RANGE).chain(std::iter::repeat_n((1.0 / UNKNOWN_FOCAL_REFINE, UNKNOWN_FOCAL_REFINE), UNKNOWN_FOCAL_ROUNDS - 1)).collect()
    } else if focal_known && tolerance > 0.0 {
        vec![(1.0 / (1.0 + tolerance), 1.0 + tolerance)]
    } else {
        Vec::new()
    }
}

/// The range of the first radial coefficient searched for an unknown camera (SIMPLE_RADIAL
/// k, in normalised image coordinates): wide-angle lenses have about -0.2, phone cameras
/// about -0.05 to 0.05.
pub const UNKNOWN_RADIAL_RANGE: (f64, f64) = (-0.3, 0.3);
/// The focal is searched with the distortion within this factor either way of the focal
/// found without it.
pub const RADIAL_FOCAL_RANGE: f64 = 1.2;

/// The first radial coefficient and focal factor (of `camera`) that score best together:
/// the pose refined on the inliers with that camera, every correspondence scored by its
/// squared reprojection error capped at `max_error_px` squared (MSAC). All
/// correspondences count, not only the inliers: the inliers found without distortion are
/// the central ones, where k matters least, and the peripheral ones rejoin as k comes
/// right. Focal and distortion trade against each other, so they are searched together:
/// a 13 x 13 grid over k in [`UNKNOWN_RADIAL_RANGE`] and the focal within
/// [`RADIAL_FOCAL_RANGE`], then a 7 x 7 grid around the best at a sixth of the steps.
pub fn search_radial_and_focal(camera: &Camera, pixels: &[(f64, f64)], points: &[Vector3<f64>], inliers: &[bool], pose: &Pose, max_error_px: f64) -> Option<(f64, f64)> {
    let (ip, ipts): (Vec<(f64, f64)>, Vec<Vector3<f64>>) = inliers.iter().zip(pixels.iter().zip(points)).filter(|(&inlier, _)| inlier).map(|(_, (&px, &pt))| (px, pt)).unzip();
    let cap = max_error_px * max_error_px;
    let score = |k1: f64, log_focal: f64| {
        let cam = camera.with_focal_scale(log_focal.exp()).with_radial_k1(k1)?;
        let p = refine_pose(&cam, &ip, &ipts, pose, 30);
        let sum: f64 = pixels
            .iter()
            .zip(points)
            .map(|(&(u, v), x)| cam.project(&p.transform(x)).map(|q| ((q.x - u).powi(2) + (q.y - v).powi(2)).min(cap)).unwrap_or(cap))
            .sum();
        Some(sum)
    };
    let (k_range, f_range) = (UNKNOWN_RADIAL_RANGE, (1.0 / RADIAL_FOCAL_RANGE).ln()..=RADIAL_FOCAL_RANGE.ln());
    let (k_step, f_step) = ((k_range.1 - k_range.0) / 12.0, (f_range.end() - f_range.start()) / 12.0);
    let grid = |k0: f64, f0: f64, ks: f64, fs: f64, half: i32| -> Option<(f64, f64, f64)> {
        let mut best: Option<(f64, f64, f64)> = None;
        for i in -half..=half {
            for j in -half..=half {
                let k = (k0 + ks * i as f64).clamp(k_range.0, k_range.1);
                let f = (f0 + fs * j as f64).clamp(*f_range.start(), *f_range.end());
                let e = score(k, f)?;
                if best.is_none_or(|b| e < b.0) {
                    best = Some((e, k, f));
                }
            }
        }
        best
    };
    let (_, k, f) = grid(0.5 * (k_range.0 + k_range.1), 0.0, k_step, f_step, 6)?;
    let (_, k, f) = grid(k, f, k_step / 6.0, f_step / 6.0, 3)?;
    Some((k, f.exp()))
}

/// The radial distortion of an unknown camera, searched with its focal on the inliers of
/// `result` (found with `camera`), kept when RANSAC with the new camera keeps its inliers
/// (within [`FOCAL_SEARCH_MAX_INLIER_LOSS`]). Returns the camera found (none if it was not
/// kept) and the RANSAC result that goes with it.
pub fn search_distortion(
    camera: &Camera,
    pixels: &[(f64, f64)],
    points: &[Vector3<f64>],
    result: RansacReport<Pose>,
    opts: &RansacOptions,
    scoring: &Scoring,
    min_inliers: usize,
) -> (Option<Camera>, RansacReport<Pose>) {
    if result.num_inliers < min_inliers {
        return (None, result);
    }
    let found = search_radial_and_focal(camera, pixels, points, &result.inliers, &result.model, opts.max_error_px);
    let Some(cam) = found.and_then(|(k1, factor)| camera.with_focal_scale(factor).with_radial_k1(k1)) else {
        return (None, result);
    };
    match estimate_absolute_pose(&cam, pixels, points, opts, scoring) {
        Some(r) if r.num_inliers as f64 >= (1.0 - FOCAL_SEARCH_MAX_INLIER_LOSS) * result.num_inliers as f64 => (Some(cam), r),
        _ => (None, result),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimators::synthetic;
    use rand::SeedableRng;

    #[test]
    fn the_focal_search_recovers_a_focal_three_percent_off() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let truth = synthetic::cameras().remove(2).with_focal_scale(1.03);
        let scene = synthetic::scene(&mut rng, &truth, 300, 0.0, 0.3);
        // The pose the search starts from: the true one, seen through the wrong focal.
        let given = truth.with_focal_scale(1.0 / 1.03);
        let start = refine_pose(&given, &scene.pixels, &scene.points, &scene.pose, 30);
        let factor = search_focal_factor(&given, &scene.pixels, &scene.points, &start, 1.0 / 1.05, 1.05);
        assert!((factor - 1.03).abs() < 0.003, "factor {factor}");
        // Outside the tolerance the search stops at its edge instead of wandering off.
        let capped = search_focal_factor(&given, &scene.pixels, &scene.points, &start, 1.0 / 1.02, 1.02);
        assert!((capped - 1.02).abs() < 0.002, "capped factor {capped}");
    }

    /// `count` points seen by `truth` at `pose`, at depths in `depths` along the rays of
    /// random pixels; every `outlier_every`-th pixel is replaced by a random one, the
    /// others get Gaussian noise of `noise_px`.
    fn observed(
        rng: &mut impl rand::Rng,
        truth: &Camera,
        pose: &Pose,
        count: usize,
        depths: std::ops::Range<f64>,
        outlier_every: usize,
        noise_px: f64,
    ) -> (Vec<(f64, f64)>, Vec<Vector3<f64>>) {
        use rand_distr::Distribution;
        let (w, h) = ((truth.width - 1) as f64, (truth.height - 1) as f64);
        let noise = rand_distr::Normal::new(0.0, noise_px).unwrap();
        let (mut pixels, mut points) = (Vec::new(), Vec::new());
        for k in 0..count {
            let px = (rng.random_range(0.0..w), rng.random_range(0.0..h));
            let n = truth.unproject(px.0, px.1);
            points.push(pose.inverse().transform(&(Vector3::new(n.x, n.y, 1.0) * rng.random_range(depths.clone()))));
            pixels.push(if k % outlier_every == 0 { (rng.random_range(0.0..w), rng.random_range(0.0..h)) } else { (px.0 + noise.sample(rng), px.1 + noise.sample(rng)) });
        }
        (pixels, points)
    }

    /// A telephoto view (focal 2.25 x the default guess) of points 25 to 40 m away, as
    /// sacre_coeur's distant views: the rounds of search find the focal and the pose.
    #[test]
    fn an_unknown_telephoto_focal_is_found_by_the_rounds_of_search() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(21);
        let guess = Camera::simple_radial(1000, 700, crate::camera::DEFAULT_FOCAL_FACTOR * 1000.0);
        let truth = guess.with_focal_scale(2.25);
        let pose = synthetic::random_pose(&mut rng);
        // A quarter outliers: random pixels.
        let (pixels, points) = observed(&mut rng, &truth, &pose, 400, 25.0..40.0, 4, 0.7);
        let opts = RansacOptions::default();
        let first = estimate_absolute_pose(&guess, &pixels, &points, &opts, &Scoring::Inliers).expect("a pose with the guessed focal");
        let ranges = focal_search_ranges(false, true, 0.05);
        let (camera, result) = search_focal(&guess, &pixels, &points, first, &ranges, &opts, &Scoring::Inliers, 12);
        let focal = camera.expect("the search keeps a camera").mean_focal();
        assert!((focal / truth.mean_focal() - 1.0).abs() < 0.02, "focal {focal} against {}", truth.mean_focal());
        let depth = 32.5;
        assert!(result.model.position_error(&pose) < 0.02 * depth, "position error {}", result.model.position_error(&pose));
        assert!(result.model.rotation_error_deg(&pose) < 0.5, "rotation error {}", result.model.rotation_error_deg(&pose));
    }

    /// A wide-angle camera (k = -0.18) whose focal and distortion are unknown: the pose,
    /// the focal and k come back.
    #[test]
    fn an_unknown_radial_distortion_is_found_after_the_focal() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(33);
        let guess = Camera::simple_radial(1200, 800, crate::camera::DEFAULT_FOCAL_FACTOR * 1200.0);
        let truth = guess.with_focal_scale(0.62).with_radial_k1(-0.18).unwrap();
        let pose = synthetic::random_pose(&mut rng);
        let (pixels, points) = observed(&mut rng, &truth, &pose, 500, 4.0..15.0, 5, 0.5);
        let opts = RansacOptions::default();
        let first = estimate_absolute_pose(&guess, &pixels, &points, &opts, &Scoring::Inliers).expect("a pose with the guess");
        let (focal_camera, result) = search_focal(&guess, &pixels, &points, first, &focal_search_ranges(false, true, 0.0), &opts, &Scoring::Inliers, 12);
        let focal_camera = focal_camera.unwrap_or(guess);
        let (camera, result) = search_distortion(&focal_camera, &pixels, &points, result, &opts, &Scoring::Inliers, 12);
        let camera = camera.expect("the distortion search keeps a camera");
        assert!((camera.radial_k1() + 0.18).abs() < 0.02, "k1 {}", camera.radial_k1());
        assert!((camera.mean_focal() / truth.mean_focal() - 1.0).abs() < 0.01, "focal {} against {}", camera.mean_focal(), truth.mean_focal());
        assert!(result.model.position_error(&pose) < 0.01 * 9.5, "position error {}", result.model.position_error(&pose));
        assert!(result.num_inliers >= 390, "{} inliers", result.num_inliers);
    }
}
