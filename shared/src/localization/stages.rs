//! The paper's verification stages as pure functions: the semantic consistency weight
//! (SCW, Eq. 1), candidate selection and pose clustering against wrong retrievals (the
//! adaptive ordinal cost of depth consistency verification, Eqs. 3-4, is
//! [`crate::depth::adaptive_ordinal_cost`], which the map's calibration uses too). The rules of
//! the semantic consistency check (SCC) and DCV's threshold are in [`super::rules`].

use crate::geometry::Pose;

/// Eq. 1: S_R = (a1 S_c + a2 S_f) / (a1 + a2), with S_c the homography inliers and S_f
/// the matches whose two keypoints carry the same semantic label.
pub fn semantic_consistency_weight(homography_inliers: usize, same_label_matches: usize, alpha1: f64, alpha2: f64) -> f64 {
    let denom = alpha1 + alpha2;
    if denom <= 0.0 {
        return 0.0;
    }
    (alpha1 * homography_inliers as f64 + alpha2 * same_label_matches as f64) / denom
}

/// Candidates kept after SCW re-ranking: the `top_n` highest S_R that reach
/// `min_ratio` x the best (and are positive), best first.
pub fn select_candidates(weights: &[f64], top_n: usize, min_ratio: f64) -> Vec<usize> {
    let best = weights.iter().copied().fold(0.0, f64::max);
    let mut order: Vec<usize> = (0..weights.len()).filter(|&i| weights[i] > 0.0 && weights[i] >= min_ratio * best).collect();
    order.sort_by(|&a, &b| weights[b].total_cmp(&weights[a]).then(a.cmp(&b)));
    order.truncate(top_n);
    order
}

/// Why SCC dropped a 2D-3D match.
/// The largest set of mutually consistent poses: for each pose, the poses within
/// `max_distance` of its camera centre and `max_angle_deg` of its orientation; the
/// largest such neighbourhood wins (ties: the earlier pose). Returns the indices of the
/// members (into `poses`; `None` entries never belong).
pub fn largest_pose_cluster(poses: &[Option<Pose>], max_distance: f64, max_angle_deg: f64) -> Vec<usize> {
    let close = |a: &Pose, b: &Pose| a.position_error(b) <= max_distance && a.rotation_error_deg(b) <= max_angle_deg;
    let mut best: Vec<usize> = Vec::new();
    for p in poses.iter().flatten() {
        let members: Vec<usize> = poses.iter().enumerate().filter_map(|(j, q)| q.as_ref().filter(|q| close(p, q)).map(|_| j)).collect();
        if members.len() > best.len() {
            best = members;
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{UnitQuaternion, Vector3};

    #[test]
    fn scw_is_the_weighted_mean_of_eq_1() {
        assert_eq!(semantic_consistency_weight(100, 50, 1.0, 1.0), 75.0);
        assert_eq!(semantic_consistency_weight(100, 50, 3.0, 1.0), 87.5);
        assert_eq!(select_candidates(&[10.0, 80.0, 30.0, 79.0, 0.0], 2, 0.3), vec![1, 3]);
        assert_eq!(select_candidates(&[10.0, 80.0, 30.0], 5, 0.3), vec![1, 2]);
        assert!(select_candidates(&[0.0, 0.0], 3, 0.5).is_empty());
    }

    #[test]
    fn clustering_rejects_poses_from_wrong_retrievals() {
        let at = |x: f64, yaw: f64| {
            let r = UnitQuaternion::from_euler_angles(0.0, yaw.to_radians(), 0.0);
            Some(Pose { rotation: r, translation: -(r * Vector3::new(x, 0.0, 0.0)) })
        };
        let poses = vec![at(0.0, 0.0), at(10.0, 90.0), at(0.1, 2.0), None, at(0.05, -1.0), at(0.0, 60.0)];
        assert_eq!(largest_pose_cluster(&poses, 0.5, 10.0), vec![0, 2, 4]);
        assert!(largest_pose_cluster(&[None, None], 1.0, 1.0).is_empty());
        // By distance alone: one orientation, two places 3 m apart (2 poses against 3).
        let by_distance = vec![at(0.0, 5.0), at(3.0, 5.0), at(3.1, 5.0), at(0.2, 5.0), at(2.9, 5.0)];
        assert_eq!(largest_pose_cluster(&by_distance, 0.5, 10.0), vec![1, 2, 4]);
        assert_eq!(largest_pose_cluster(&by_distance, 5.0, 10.0).len(), 5, "within 5 m they all agree");
        // By angle alone: one place, orientations 40 degrees apart.
        let by_angle = vec![at(1.0, 0.0), at(1.0, 40.0), at(1.0, 2.0), at(1.0, 42.0), at(1.0, 41.0)];
        assert_eq!(largest_pose_cluster(&by_angle, 0.5, 10.0), vec![1, 3, 4]);
        assert_eq!(largest_pose_cluster(&by_angle, 0.5, 50.0).len(), 5, "within 50 degrees they all agree");
    }
}
