//! The paper's verification stages as pure functions: the semantic consistency weight
//! (SCW, Eq. 1), candidate selection, pose clustering against wrong retrievals, and the
//! adaptive ordinal cost of depth consistency verification (DCV, Eqs. 3-4). The rules of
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

/// Ranks (0 = smallest) of the values, ties by index.
fn ranks(v: &[f64]) -> Vec<usize> {
    let mut order: Vec<usize> = (0..v.len()).collect();
    order.sort_by(|&a, &b| v[a].total_cmp(&v[b]).then(a.cmp(&b)));
    let mut r = vec![0; v.len()];
    for (rank, &i) in order.iter().enumerate() {
        r[i] = rank;
    }
    r
}

/// The adaptive ordinal cost of DCV (Eq. 4), divided by its mean: for match k with
/// estimated depth EDV_k (Eq. 3, from the pose) and predicted depth PDV_k (from the depth
/// network), `C_k = |D[i] - D[j]|` where D holds the PDVs sorted ascending, i is the rank of
/// EDV_k among the EDVs and j the rank of PDV_k among the PDVs. Unlike a plain rank
/// difference, the cost is measured in the predicted depth's own spacing, so a swap of
/// two nearly equal depths costs little. All zeros when every cost is zero.
pub fn adaptive_ordinal_cost(estimated_depths: &[f64], predicted_depths: &[f64]) -> Vec<f64> {
    let n = estimated_depths.len().min(predicted_depths.len());
    if n == 0 {
        return Vec::new();
    }
    let (edv, pdv) = (&estimated_depths[..n], &predicted_depths[..n]);
    let mut sorted = pdv.to_vec();
    sorted.sort_by(f64::total_cmp);
    let (ri, rj) = (ranks(edv), ranks(pdv));
    let cost: Vec<f64> = (0..n).map(|k| (sorted[ri[k]] - sorted[rj[k]]).abs()).collect();
    let mean = cost.iter().sum::<f64>() / n as f64;
    if mean <= 0.0 {
        return vec![0.0; n];
    }
    cost.iter().map(|c| c / mean).collect()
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

    #[test]
    fn ordinal_cost_flags_the_match_whose_depth_order_is_wrong() {
        // Predicted depth is a monotone (non-linear) function of the true depth, except
        // for match 3, whose 3D point is far although the network sees it near.
        let edv = [1.0, 2.0, 3.0, 40.0, 5.0, 6.0, 7.0, 8.0];
        let pdv = [0.10, 0.18, 0.25, 0.05, 0.36, 0.40, 0.43, 0.45];
        let c = adaptive_ordinal_cost(&edv, &pdv);
        // By hand: D = sorted PDVs = [.05 .10 .18 .25 .36 .40 .43 .45]; EDV ranks
        // [0 1 2 7 3 4 5 6], PDV ranks [1 2 3 0 4 5 6 7]; |D[i] - D[j]| =
        // [.05 .08 .07 .40 .11 .04 .03 .02], mean 0.1.
        let by_hand = [0.5, 0.8, 0.7, 4.0, 1.1, 0.4, 0.3, 0.2];
        assert!(c.iter().zip(by_hand).all(|(a, b)| (a - b).abs() < 1e-9), "{c:?}");
        // A consistent ordering costs nothing, whatever the scale of the prediction.
        assert!(adaptive_ordinal_cost(&[1.0, 2.0, 3.0], &[10.0, 200.0, 3000.0]).iter().all(|&x| x == 0.0));
    }

    /// Two swaps of neighbouring ranks: the ordinary ordinal cost |i - j| cannot tell them
    /// apart; the adaptive one measures each in the predicted depth's own spacing, so the
    /// swap of two nearly equal depths costs little and the one across a gap costs much.
    #[test]
    fn the_adaptive_cost_differs_from_the_ordinary_one_where_depths_are_unevenly_spaced() {
        let pdv = [1.0, 1.01, 1.02, 5.0, 9.0];
        let edv = [2.0, 1.0, 3.0, 5.0, 4.0];
        let c = adaptive_ordinal_cost(&edv, &pdv);
        // D[i] - D[j]: 0.01, 0.01, 0, 4, 4 (mean 1.604).
        let mean = 8.02 / 5.0;
        let by_hand = [0.01 / mean, 0.01 / mean, 0.0, 4.0 / mean, 4.0 / mean];
        assert!(c.iter().zip(by_hand).all(|(a, b)| (a - b).abs() < 1e-9), "{c:?}");
        // The ordinary cost: ranks differ by one for all four swapped matches.
        let ordinary = [1.0, 1.0, 0.0, 1.0, 1.0];
        assert!(c[0] < 0.01 && c[3] > 2.4, "the two swaps cost differently: {c:?}, ordinary {ordinary:?}");
    }
}
