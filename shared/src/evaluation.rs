//! Evaluation measures: matching accuracy against a known homography, as in HPatches
//! (the paper's Fig. 3), and localization recall at (metres, degrees) thresholds, as on
//! visuallocalization.net.

use std::collections::BTreeMap;

use nalgebra::Matrix3;
use serde::Serialize;

use crate::geometry::Pose;

use crate::features::Keypoint;
use crate::geometry::apply_homography;
use crate::matching::Match;

/// Reprojection error, in pixels of the second image, of each match under the true
/// homography `h` from the first image to the second.
pub fn match_errors(first: &[Keypoint], second: &[Keypoint], matches: &[Match], h: &Matrix3<f64>) -> Vec<f64> {
    matches
        .iter()
        .map(|m| {
            let a = &first[m.query as usize];
            let b = &second[m.train as usize];
            match apply_homography(h, a.x as f64, a.y as f64) {
                Some((x, y)) => ((x - b.x as f64).powi(2) + (y - b.y as f64).powi(2)).sqrt(),
                None => f64::INFINITY,
            }
        })
        .collect()
}

/// Fraction of errors at most each threshold (0 when there are no matches).
pub fn accuracy_at(errors: &[f64], thresholds: &[f64]) -> Vec<f64> {
    thresholds
        .iter()
        .map(|&t| if errors.is_empty() { 0.0 } else { errors.iter().filter(|&&e| e <= t).count() as f64 / errors.len() as f64 })
        .collect()
}

/// Keeps the keypoints of `set` whose image under `h` falls inside a `width` x `height`
/// image (the covisible part), returning their indices.
pub fn covisible(keypoints: &[Keypoint], h: &Matrix3<f64>, width: u32, height: u32) -> Vec<usize> {
    keypoints
        .iter()
        .enumerate()
        .filter(|(_, k)| {
            apply_homography(h, k.x as f64, k.y as f64)
                .is_some_and(|(x, y)| x >= 0.0 && y >= 0.0 && x <= width as f64 - 1.0 && y <= height as f64 - 1.0)
        })
        .map(|(i, _)| i)
        .collect()
}

/// One (metres, degrees) threshold and the fraction of ground-truth queries within it.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Recall {
    pub meters: f64,
    pub degrees: f64,
    pub fraction: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct PoseEvaluation {
    pub recall: Vec<Recall>,
    /// Over the localized queries that have ground truth; NaN when none.
    pub median_position_error_m: f64,
    pub median_rotation_error_deg: f64,
    /// The largest position error of a localized query; NaN when none.
    pub max_position_error_m: f64,
    /// The root mean square of the localized queries' position errors; NaN when none.
    /// Over a handful of queries the median is whichever query falls in the middle (on
    /// strecha Herz-Jesus-P25 one query of eight moving by 3 mm moved it by 1 mm); this
    /// weighs every query.
    pub rms_position_error_m: f64,
    /// Ground-truth queries without an estimate (they count as failures).
    pub missing: usize,
    pub total: usize,
    /// Per query: (position error m, rotation error deg), for those localized.
    #[serde(rename = "per_query")]
    pub errors: BTreeMap<String, (f64, f64)>,
}

/// The median (mean of the middle two for an even count); NaN when empty.
pub fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// The `q`-quantile of values sorted ascending: the nearest rank, no interpolation;
/// `None` when empty.
pub fn quantile(sorted: &[f64], q: f64) -> Option<f64> {
    (!sorted.is_empty()).then(|| sorted[((q * (sorted.len() - 1) as f64).round() as usize).min(sorted.len() - 1)])
}

/// Parses thresholds written `"0.25,2;0.5,5;5,10"` (metres,degrees pairs).
pub fn parse_thresholds(text: &str) -> Option<Vec<(f64, f64)>> {
    text.split(';')
        .filter(|s| !s.trim().is_empty())
        .map(|pair| {
            let mut it = pair.split(',').map(|v| v.trim().parse::<f64>());
            match (it.next(), it.next(), it.next()) {
                (Some(Ok(m)), Some(Ok(d)), None) if m >= 0.0 && d >= 0.0 => Some((m, d)),
                _ => None,
            }
        })
        .collect()
}

/// Recall and median errors of estimated poses against ground truth. Estimates for
/// images without ground truth are ignored; ground truth without an estimate is missing.
pub fn evaluate_poses(estimates: &BTreeMap<String, Pose>, ground_truth: &BTreeMap<String, Pose>, thresholds: &[(f64, f64)]) -> PoseEvaluation {
    let errors: BTreeMap<String, (f64, f64)> = ground_truth
        .iter()
        .filter_map(|(name, gt)| estimates.get(name).map(|e| (name.clone(), (e.position_error(gt), e.rotation_error_deg(gt)))))
        .collect();
    let total = ground_truth.len();
    let recall = thresholds
        .iter()
        .map(|&(meters, degrees)| {
            let ok = errors.values().filter(|&&(p, r)| p <= meters && r <= degrees).count();
            Recall { meters, degrees, fraction: if total == 0 { 0.0 } else { ok as f64 / total as f64 } }
        })
        .collect();
    PoseEvaluation {
        recall,
        median_position_error_m: median(errors.values().map(|e| e.0).collect()),
        median_rotation_error_deg: median(errors.values().map(|e| e.1).collect()),
        max_position_error_m: errors.values().map(|e| e.0).fold(f64::NAN, f64::max),
        rms_position_error_m: if errors.is_empty() { f64::NAN } else { (errors.values().map(|e| e.0 * e.0).sum::<f64>() / errors.len() as f64).sqrt() },
        missing: total - errors.len(),
        total,
        errors,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pose_recall_counts_missing_queries_as_failures() {
        let gt: BTreeMap<String, Pose> = ["a", "b", "c"].iter().map(|n| (n.to_string(), Pose::identity())).collect();
        let mut est = BTreeMap::new();
        est.insert("a".to_string(), Pose::identity());
        let mut off = Pose::identity();
        off.translation.x = 0.3; // centre moves by 0.3 m
        est.insert("b".to_string(), off);
        est.insert("zzz".to_string(), Pose::identity());
        let ev = evaluate_poses(&est, &gt, &parse_thresholds("0.25,2;0.5,5").unwrap());
        assert_eq!(ev.total, 3);
        assert_eq!(ev.missing, 1);
        assert!((ev.recall[0].fraction - 1.0 / 3.0).abs() < 1e-12);
        assert!((ev.recall[1].fraction - 2.0 / 3.0).abs() < 1e-12);
        assert!((ev.median_position_error_m - 0.15).abs() < 1e-12);
        assert!((ev.max_position_error_m - 0.3).abs() < 1e-12);
        // sqrt((0^2 + 0.3^2) / 2)
        assert!((ev.rms_position_error_m - 0.3 / 2f64.sqrt()).abs() < 1e-12);
        let json = serde_json::to_value(&ev).unwrap();
        assert_eq!(json["per_query"]["b"][0].as_f64(), Some(0.3), "{json}");
        assert!(json["per_query"].get("zzz").is_none() && json["per_query"].get("c").is_none());
        assert!(parse_thresholds("0.25;2").is_none());
        assert!(parse_thresholds("a,b").is_none());
    }

    fn kp(x: f32, y: f32) -> Keypoint {
        Keypoint { x, y, scale: 1.0, score: 1.0, reliability: 1.0, repeatability: 1.0 }
    }

    #[test]
    fn errors_and_accuracy_under_a_translation() {
        let h = Matrix3::new(1.0, 0.0, 10.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0);
        let a = [kp(0.0, 0.0), kp(5.0, 5.0)];
        let b = [kp(10.0, 0.0), kp(15.0, 9.0)];
        let m = [Match { query: 0, train: 0, similarity: 1.0 }, Match { query: 1, train: 1, similarity: 1.0 }];
        let e = match_errors(&a, &b, &m, &h);
        assert_eq!(e, vec![0.0, 4.0]);
        assert_eq!(accuracy_at(&e, &[1.0, 4.0]), vec![0.5, 1.0]);
        assert_eq!(covisible(&a, &h, 12, 12), vec![0]);
    }
}
