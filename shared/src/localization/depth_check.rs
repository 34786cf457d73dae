//! Depth consistency verification (DCV, paper Sec. 2.4) of one candidate's
//! correspondences, with that candidate's own pose: the estimated depth of each match
//! (Eq. 3, its 3D point in the candidate's camera frame) against the depth the network
//! predicts at its pixel, compared by the adaptive ordinal cost (Eq. 4, divided by its
//! mean). Matches whose cost exceeds the threshold are flagged; the flagged ones go
//! before the pooled RANSAC unless the geometry speaks for them (the safeguard below).

use nalgebra::Vector3;

use super::correspondences::Correspondence;
use crate::depth::adaptive_ordinal_cost;
use super::LocalizerConfig;
use crate::camera::Camera;
use crate::depth::DepthMap;
use crate::estimators::{estimate_absolute_pose, RansacOptions, RansacReport, Scoring};
use crate::geometry::Pose;

/// What DCV did to one candidate's correspondences (indices into them).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct DepthCheck {
    /// The normalised adaptive ordinal cost of each correspondence.
    pub costs: Vec<f64>,
    /// Correspondences whose cost exceeds the threshold.
    pub flagged: Vec<usize>,
    /// Flagged correspondences kept by the safeguard.
    pub restored: Vec<usize>,
    /// Per correspondence: it goes on to the pooled RANSAC.
    pub kept: Vec<bool>,
}

impl DepthCheck {
    pub fn removed(&self) -> usize {
        self.flagged.len() - self.restored.len()
    }
}

/// DCV of `matches` (one candidate's, after SCC) with the candidate's pose `pose`,
/// flagging costs above `threshold` ([`super::rules::DepthRules`]).
///
/// The safeguard ("false detections ... are neglected by comparing the reprojection error
/// before and after being removed"): the pose is estimated again without the flagged
/// matches, and a flagged match whose reprojection error under that pose is within the
/// RANSAC threshold agrees with the geometry of the others, so the depth network, not the
/// match, is taken to be wrong, and the match is kept. The comparison is per match and
/// against a pose the flagged matches did not shape, so it cannot be won by refitting.
/// Nothing is removed when fewer than `min_inliers` matches would remain.
pub fn depth_consistency(camera: &Camera, matches: &[Correspondence], pose: &Pose, depth: &DepthMap, threshold: f64, ransac: &RansacOptions, config: &LocalizerConfig) -> DepthCheck {
    let n = matches.len();
    let estimated: Vec<f64> = matches.iter().map(|m| pose.transform(&m.point).z).collect();
    let predicted: Vec<f64> = matches.iter().map(|m| depth.depth_at(m.pixel.0 as f32, m.pixel.1 as f32) as f64).collect();
    let costs = adaptive_ordinal_cost(&estimated, &predicted);
    let flagged: Vec<usize> = (0..n).filter(|&k| costs[k] > threshold).collect();
    let mut check = DepthCheck { costs, restored: flagged.clone(), flagged, kept: vec![true; n] };
    let unflagged: Vec<usize> = (0..n).filter(|&k| check.costs[k] <= threshold).collect();
    if check.flagged.is_empty() || unflagged.len() < config.min_inliers {
        return check;
    }
    let (pixels, points): (Vec<(f64, f64)>, Vec<Vector3<f64>>) = unflagged.iter().map(|&k| (matches[k].pixel, matches[k].point)).unzip();
    let Some(without) = estimate_absolute_pose(camera, &pixels, &points, ransac, &Scoring::Inliers) else {
        return check;
    };
    let within = |m: &Correspondence| {
        let p = without.model.transform(&m.point);
        camera.project(&p).is_some_and(|px| (px.x - m.pixel.0).hypot(px.y - m.pixel.1) < ransac.max_error_px)
    };
    check.restored = check.flagged.iter().copied().filter(|&k| within(&matches[k])).collect();
    for &k in &check.flagged {
        check.kept[k] = check.restored.contains(&k);
    }
    check
}

/// The camera for DCV when the query's is a guess: the one the pooled RANSAC and the
/// intrinsics search find on the matches of the `used` candidates (before DCV); `None`
/// when they find none or keep the guess.
pub fn camera_for_dcv(guess: &Camera, per_candidate: &[Vec<Correspondence>], used: &[usize], ransac: &RansacOptions, config: &LocalizerConfig) -> Option<Camera> {
    let pool = super::correspondences::pool_correspondences(per_candidate, used);
    if pool.len() < config.min_inliers.max(4) {
        return None;
    }
    super::pose::estimate_pose(guess, &pool, None, false, ransac, config)?.estimated_camera
}

/// DCV of every candidate in `used` that has a pose, each with its own pose; the matches
/// DCV removes are taken out of `per_candidate`. Returns, per candidate checked, what DCV
/// did and the matches it checked (before removal, in the order of the check's indices).
#[allow(clippy::type_complexity, clippy::too_many_arguments)]
pub fn verify_candidates(
    camera: &Camera,
    per_candidate: &mut [Vec<Correspondence>],
    used: &[usize],
    poses: &[Option<RansacReport<Pose>>],
    depth: &DepthMap,
    threshold: f64,
    ransac: &RansacOptions,
    config: &LocalizerConfig,
) -> Vec<(usize, DepthCheck, Vec<Correspondence>)> {
    let mut out = Vec::new();
    for &c in used {
        let Some(pose) = &poses[c] else { continue };
        let check = depth_consistency(camera, &per_candidate[c], &pose.model, depth, threshold, ransac, config);
        let checked = per_candidate[c].clone();
        let mut keep = check.kept.iter();
        per_candidate[c].retain(|_| *keep.next().unwrap_or(&true));
        out.push((c, check, checked));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimators::synthetic::{cameras, random_pose};
    use rand::{Rng, SeedableRng};

    /// 200 matches at integer pixels (so that the depth map is read exactly there) of a
    /// candidate whose pose is right; the network's depth is a monotone function of the
    /// true depth everywhere but at two planted sets, where it sees near what is far:
    /// 10 right matches (the network is wrong there) and 10 wrong ones (their pixel is
    /// not where their point projects).
    #[test]
    fn dcv_flags_the_depth_inconsistent_matches_and_keeps_those_the_geometry_confirms() {
        let camera = &cameras()[1];
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        let pose = random_pose(&mut rng);
        let (w, h) = (camera.width as usize, camera.height as usize);
        let mut depth_values = vec![1.0f32; w * h];
        let (mut matches, mut network_wrong, mut match_wrong) = (Vec::new(), Vec::new(), Vec::new());
        for k in 0..200 {
            let (x, y) = (10 + 4 * (k % 40), 10 + 11 * (k / 40));
            let planted = k % 10 == 7;
            let depth = if planted { rng.random_range(11.5..12.0) } else { rng.random_range(2.0..11.0) };
            // The wrong matches' points lie on another ray, 40 px away.
            let ray_px = if planted && k % 20 == 17 { (x as f64 + 40.0, y as f64) } else { (x as f64, y as f64) };
            let n = camera.unproject(ray_px.0, ray_px.1);
            let point = pose.inverse().transform(&(Vector3::new(n.x, n.y, 1.0) * depth));
            depth_values[y * w + x] = if planted { 2.0f32.sqrt() } else { (depth as f32).sqrt() };
            matches.push(Correspondence { pixel: (x as f64, y as f64), point, point_id: k as u32, extractor: 0, query_keypoint: k, map_keypoint: k, candidate: 0 });
            match (planted, k % 20 == 17) {
                (true, true) => match_wrong.push(k),
                (true, false) => network_wrong.push(k),
                _ => {}
            }
        }
        let mut map = vec![w as f32, h as f32, 1.0, 1.0];
        map.extend(depth_values);
        let depth = DepthMap::from_f32s(&map).unwrap();
        let check = depth_consistency(camera, &matches, &pose, &depth, LocalizerConfig::default().dcv_threshold, &RansacOptions::default(), &LocalizerConfig::default());
        let mut planted: Vec<usize> = network_wrong.iter().chain(&match_wrong).copied().collect();
        planted.sort();
        assert_eq!(check.flagged, planted);
        assert_eq!(check.restored, network_wrong, "the geometry confirms the right matches");
        assert_eq!(check.removed(), match_wrong.len());
        let dropped: Vec<usize> = (0..matches.len()).filter(|&k| !check.kept[k]).collect();
        assert_eq!(dropped, match_wrong);
        // Too few matches to judge: nothing is removed.
        let few = depth_consistency(camera, &matches[..11], &pose, &depth, LocalizerConfig::default().dcv_threshold, &RansacOptions::default(), &LocalizerConfig::default());
        assert!(few.kept.iter().all(|&k| k));
    }
}
