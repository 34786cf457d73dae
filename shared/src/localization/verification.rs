//! Pose clustering against wrong retrievals: a pose from each candidate's own
//! correspondences, and only the candidates whose poses agree go on to the pooled PnP.

use super::correspondences::Correspondence;
use super::stages::largest_pose_cluster;
use super::LocalizerConfig;
use crate::camera::Camera;
use crate::estimators::{estimate_absolute_pose, RansacOptions, Scoring};
use crate::geometry::Pose;

/// Which candidates go on, and why the others do not.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Clustering {
    /// Candidates whose correspondences are pooled, in ranking order.
    pub used: Vec<usize>,
    /// Kept candidates without a single 2D-3D correspondence.
    pub without_matches: Vec<usize>,
    /// Candidates whose own pose is outside the largest cluster.
    pub outside_cluster: Vec<usize>,
    /// (candidate, inliers of its own pose), for the candidates that got one.
    pub pose_inliers: Vec<(usize, usize)>,
}

/// With `with_clustering` and more than one candidate with correspondences: a pose per
/// candidate (RANSAC on its own correspondences), and the largest set of poses within
/// `cluster_distance_fraction` of the scene scale and `cluster_angle_deg` of each other.
/// A candidate whose pose has fewer than `cluster_min_inliers` inliers takes no part.
pub fn cluster_candidates(
    camera: &Camera,
    per_candidate: &[Vec<Correspondence>],
    kept: &[usize],
    with_clustering: bool,
    ransac: &RansacOptions,
    scene_scale: f64,
    config: &LocalizerConfig,
) -> Clustering {
    let mut out = Clustering::default();
    (out.used, out.without_matches) = kept.iter().partition(|&&c| !per_candidate[c].is_empty());
    if !with_clustering || out.used.len() < 2 {
        return out;
    }
    let poses: Vec<Option<Pose>> = out
        .used
        .iter()
        .map(|&c| {
            let (pixels, points): (Vec<_>, Vec<_>) = per_candidate[c].iter().map(|m| (m.pixel, m.point)).unzip();
            let r = estimate_absolute_pose(camera, &pixels, &points, ransac, &Scoring::Inliers)?;
            out.pose_inliers.push((c, r.num_inliers));
            (r.num_inliers >= config.cluster_min_inliers).then_some(r.model)
        })
        .collect();
    let members = largest_pose_cluster(&poses, config.cluster_distance_fraction * scene_scale, config.cluster_angle_deg);
    if !members.is_empty() {
        let inside: Vec<usize> = members.iter().map(|&i| out.used[i]).collect();
        out.outside_cluster = out.used.iter().copied().filter(|c| !inside.contains(c)).collect();
        out.used = inside;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimators::synthetic::{cameras, scene};
    use rand::SeedableRng;

    fn correspondences_of(s: &crate::estimators::synthetic::Scene, candidate: usize) -> Vec<Correspondence> {
        s.pixels
            .iter()
            .zip(&s.points)
            .enumerate()
            .map(|(k, (&pixel, &point))| Correspondence { pixel, point, point_id: k as u32, extractor: 0, query_keypoint: k, candidate })
            .collect()
    }

    #[test]
    fn the_candidate_whose_pose_disagrees_is_left_out() {
        let camera = &cameras()[1];
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(8);
        let right = scene(&mut rng, camera, 150, 0.2, 0.5);
        // A wrong retrieval: matches that agree with each other, on another pose.
        let wrong = scene(&mut rng, camera, 150, 0.2, 0.5);
        let mut per_candidate = vec![correspondences_of(&right, 0), correspondences_of(&wrong, 1), Vec::new(), correspondences_of(&right, 3)];
        per_candidate[3].truncate(100);
        let config = LocalizerConfig::default();
        let clustering = cluster_candidates(camera, &per_candidate, &[0, 1, 2, 3], true, &RansacOptions::default(), 10.0, &config);
        assert_eq!(clustering.used, vec![0, 3]);
        assert_eq!(clustering.outside_cluster, vec![1]);
        assert_eq!(clustering.without_matches, vec![2]);
        assert_eq!(clustering.pose_inliers.iter().map(|&(c, _)| c).collect::<Vec<_>>(), vec![0, 1, 3]);
        // Without clustering, every candidate with matches goes on.
        let off = cluster_candidates(camera, &per_candidate, &[0, 1, 2, 3], false, &RansacOptions::default(), 10.0, &config);
        assert_eq!((off.used, off.without_matches, off.pose_inliers.len()), (vec![0, 1, 3], vec![2], 0));
    }
}
