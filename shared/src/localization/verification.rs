//! Pose clustering against wrong retrievals: a pose from each candidate's own
//! correspondences, and only the candidates whose poses agree go on to the pooled PnP.

use super::correspondences::Correspondence;
use super::stages::largest_pose_cluster;
use super::LocalizerConfig;
use crate::camera::Camera;
use crate::estimators::{estimate_absolute_pose, RansacOptions, RansacReport, Scoring};
use crate::geometry::Pose;

/// A pose for each of `candidates` (indices into `per_candidate`) from its own
/// correspondences (RANSAC, Eq. 5); `None` for the others and where RANSAC finds none.
/// These poses drive both the clustering and each candidate's DCV.
pub fn candidate_poses(camera: &Camera, per_candidate: &[Vec<Correspondence>], candidates: &[usize], ransac: &RansacOptions) -> Vec<Option<RansacReport<Pose>>> {
    let mut poses = vec![None; per_candidate.len()];
    for &c in candidates {
        let (pixels, points): (Vec<_>, Vec<_>) = per_candidate[c].iter().map(|m| (m.pixel, m.point)).unzip();
        poses[c] = estimate_absolute_pose(camera, &pixels, &points, ransac, &Scoring::Inliers);
    }
    poses
}

/// Which candidates go on, and why the others do not.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Clustering {
    /// Candidates whose correspondences are pooled, in ranking order.
    pub used: Vec<usize>,
    /// Candidates whose own pose is outside the largest cluster.
    pub outside_cluster: Vec<usize>,
}

/// The candidates with correspondences (`with_matches`, in ranking order) whose poses
/// agree: with `with_clustering` and more than one of them, the largest set of poses
/// within `cluster_distance_fraction` of the scene scale and `cluster_angle_deg` of each
/// other. A candidate whose pose has fewer than `cluster_min_inliers` inliers takes no
/// part. Without a cluster (or with clustering off) every candidate goes on.
pub fn cluster_candidates(with_matches: &[usize], poses: &[Option<RansacReport<Pose>>], with_clustering: bool, scene_scale: f64, config: &LocalizerConfig) -> Clustering {
    let mut out = Clustering { used: with_matches.to_vec(), outside_cluster: Vec::new() };
    if !with_clustering || with_matches.len() < 2 {
        return out;
    }
    let usable: Vec<Option<Pose>> =
        with_matches.iter().map(|&c| poses[c].as_ref().filter(|r| r.num_inliers >= config.cluster_min_inliers).map(|r| r.model)).collect();
    let members = largest_pose_cluster(&usable, config.cluster_distance_fraction * scene_scale, config.cluster_angle_deg);
    if !members.is_empty() {
        let inside: Vec<usize> = members.iter().map(|&i| with_matches[i]).collect();
        out.outside_cluster = with_matches.iter().copied().filter(|c| !inside.contains(c)).collect();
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
            .map(|(k, (&pixel, &point))| Correspondence { pixel, point, point_id: k as u32, extractor: 0, query_keypoint: k, map_keypoint: k, candidate })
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
        let with_matches = [0, 1, 3];
        let poses = candidate_poses(camera, &per_candidate, &with_matches, &RansacOptions::default());
        assert!(poses[2].is_none() && [0, 1, 3].iter().all(|&c| poses[c].is_some()));
        let clustering = cluster_candidates(&with_matches, &poses, true, 10.0, &config);
        assert_eq!(clustering.used, vec![0, 3]);
        assert_eq!(clustering.outside_cluster, vec![1]);
        // Without clustering, every candidate with matches goes on.
        let off = cluster_candidates(&with_matches, &poses, false, 10.0, &config);
        assert_eq!((off.used, off.outside_cluster.len()), (vec![0, 1, 3], 0));
    }
}
