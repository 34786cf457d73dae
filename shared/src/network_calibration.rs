//! How far the segmentation and depth networks can be trusted on the scene of one map,
//! measured by the map itself. The paper's SCC and DCV assume accurate networks; a model
//! off its domain (espnet, trained on city streets, calls a church facade "person") makes
//! their plain rules remove right matches. The map knows better than the model: every 3D
//! point's track is one physical point seen in several images, and after SfM the map knows
//! the true depth of every point in every database image.
//!
//! - [`SegmentationCalibration`]: the labels the model gives one physical point across
//!   views (co-occurrence, agreement rate), what a new view of a point with a given map
//!   label is labelled (held out from the tracks, the statistic SCC decides on), and how
//!   often each dynamic class lands on static multi-view points.
//! - [`DepthCalibration`]: per image, the rank correlation of the network's depth with the
//!   true depths of the points, and the distribution of the adaptive ordinal cost (Eq. 4)
//!   of true matches, from which DCV takes its threshold.
//!
//! All functions here are pure: the mapper gathers the inputs from the map
//! ([`crate::mapping`]), the localizer decides with the results
//! ([`crate::localization`]).

use serde::{Deserialize, Serialize};

use crate::depth::adaptive_ordinal_cost;
use crate::semantics::{LabelSet, UNLABELED};

/// What the map measured of its networks (the bundle's `network_calibration`).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct NetworkCalibration {
    pub segmentation: Option<SegmentationCalibration>,
    pub depth: Option<DepthCalibration>,
}

/// The segmentation model's behaviour on the map's tracks.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SegmentationCalibration {
    /// Class names (the map's label set), indexing the matrices.
    pub classes: Vec<String>,
    /// `cooccurrence[a][b]`: ordered pairs of two different views of one track whose labels
    /// are a and b (symmetric).
    pub cooccurrence: Vec<Vec<u64>>,
    /// `held_out[m][q]`: views labelled q whose track's other views vote m by a strict
    /// majority: a new view of a point the map labels m, as a query is (ties left out).
    pub held_out: Vec<Vec<u64>>,
    /// Tracks with at least two labelled views.
    pub tracks: usize,
    /// Fraction of view pairs (of one track) with the same label.
    pub agreement_rate: f64,
    /// Labelled keypoints of the registered images, and how many of them are views of 3D
    /// points.
    pub keypoints: u64,
    pub keypoints_on_points: u64,
    /// Every class the label set calls dynamic, with how often it lands on 3D points.
    pub dynamic_classes: Vec<DynamicClassUse>,
}

/// How often a "dynamic" class lands on the map's 3D points, which are static: they were
/// triangulated from several views.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DynamicClassUse {
    pub label: u8,
    pub name: String,
    /// Keypoints of the registered images with this label, and those that are views of
    /// 3D points.
    pub keypoints: u64,
    pub on_points: u64,
    /// The share of this class's keypoints on 3D points over the share of all labelled
    /// keypoints: about 0 for a class that moves (its keypoints do not triangulate), about
    /// 1 for a class the model puts on static structure.
    pub relative_rate: f64,
}

/// Pseudo-views of agreement added to each row of [`SegmentationCalibration::held_out`]:
/// a label the map has seen on few tracks is judged by the paper's plain rule (labels
/// agree) until the map has seen enough of it.
pub const HELD_OUT_PRIOR_VIEWS: f64 = 10.0;

impl SegmentationCalibration {
    /// The model's confusion on this map: `confusion()[a][b]` is how often a view of a
    /// point is labelled b when another view of it is labelled a (the co-occurrence,
    /// row-normalised; a row without pairs is all zeros).
    pub fn confusion(&self) -> Vec<Vec<f64>> {
        self.cooccurrence.iter().map(|row| normalised(row)).collect()
    }

    /// The probability that a new view of a point the map labels `map_label` is labelled
    /// `query_label`: the held-out share, with [`HELD_OUT_PRIOR_VIEWS`] pseudo-views of
    /// agreement. `None` for labels outside the set (or unlabelled).
    pub fn compatibility(&self, map_label: u8, query_label: u8) -> Option<f64> {
        let row = self.held_out.get(map_label as usize)?;
        let count = *row.get(query_label as usize)? as f64;
        let total: f64 = row.iter().sum::<u64>() as f64;
        let prior = if map_label == query_label { HELD_OUT_PRIOR_VIEWS } else { 0.0 };
        Some((count + prior) / (total + HELD_OUT_PRIOR_VIEWS))
    }

    /// How much likelier `query_label` is on a new view of a point the map labels
    /// `map_label` than on a view of any point: [`Self::compatibility`] over the share of
    /// `query_label` among all held-out views (with one pseudo-view per label, so that a
    /// label never seen on the map's points has a share above 0). A wrong match's query
    /// label is about independent of its point, so this is the likelihood ratio of "one
    /// physical point" against "a wrong match" that SCC decides by. `None` for labels
    /// outside the set.
    pub fn likelihood_ratio(&self, map_label: u8, query_label: u8) -> Option<f64> {
        let compatibility = self.compatibility(map_label, query_label)?;
        let n = self.held_out.len() as f64;
        let column: u64 = self.held_out.iter().map(|row| row[query_label as usize]).sum();
        let total: u64 = self.held_out.iter().flatten().sum();
        Some(compatibility / ((column as f64 + 1.0) / (total as f64 + n)))
    }

    /// The dynamic class record of `label`, if the label set calls it dynamic.
    pub fn dynamic_class(&self, label: u8) -> Option<&DynamicClassUse> {
        self.dynamic_classes.iter().find(|d| d.label == label)
    }
}

fn normalised(row: &[u64]) -> Vec<f64> {
    let total: u64 = row.iter().sum();
    row.iter().map(|&c| if total == 0 { 0.0 } else { c as f64 / total as f64 }).collect()
}

/// Per registered image, the labels of its keypoints and whether each is a view of a 3D
/// point: the input of the dynamic-class rates.
pub struct ImageKeypointLabels<'a> {
    pub labels: &'a [u8],
    pub on_point: Vec<bool>,
}

/// Measures the segmentation model on the map: `tracks` holds, per 3D point, the labels of
/// its views ([`UNLABELED`] views are left out); `images` the labels of every keypoint of
/// the registered images.
pub fn measure_segmentation(labels: &LabelSet, tracks: &[Vec<u8>], images: &[ImageKeypointLabels]) -> SegmentationCalibration {
    let n = labels.names.len();
    let mut cooccurrence = vec![vec![0u64; n]; n];
    let mut held_out = vec![vec![0u64; n]; n];
    let mut used_tracks = 0;
    for track in tracks {
        let mut counts = vec![0u64; n];
        for &l in track.iter().filter(|&&l| l != UNLABELED && (l as usize) < n) {
            counts[l as usize] += 1;
        }
        let views: u64 = counts.iter().sum();
        if views < 2 {
            continue;
        }
        used_tracks += 1;
        for a in 0..n {
            if counts[a] == 0 {
                continue;
            }
            for b in 0..n {
                cooccurrence[a][b] += counts[a] * if a == b { counts[a] - 1 } else { counts[b] };
            }
            // Each view of label a held out: the others' strict majority is the map label.
            counts[a] -= 1;
            if let Some(m) = strict_majority(&counts) {
                held_out[m][a] += counts[a] + 1;
            }
            counts[a] += 1;
        }
    }
    let pairs: u64 = cooccurrence.iter().flatten().sum();
    let agreeing: u64 = (0..n).map(|a| cooccurrence[a][a]).sum();
    let (mut keypoints, mut keypoints_on_points) = (0u64, 0u64);
    let (mut per_class, mut per_class_on_points) = (vec![0u64; n], vec![0u64; n]);
    for im in images {
        for (&l, &on) in im.labels.iter().zip(&im.on_point) {
            if (l as usize) < n {
                keypoints += 1;
                per_class[l as usize] += 1;
                keypoints_on_points += on as u64;
                per_class_on_points[l as usize] += on as u64;
            }
        }
    }
    let overall = keypoints_on_points as f64 / keypoints.max(1) as f64;
    let dynamic_classes = (0..n)
        .filter(|&l| labels.dynamic[l])
        .map(|l| {
            let rate = per_class_on_points[l] as f64 / per_class[l].max(1) as f64;
            DynamicClassUse {
                label: l as u8,
                name: labels.names[l].clone(),
                keypoints: per_class[l],
                on_points: per_class_on_points[l],
                relative_rate: if overall > 0.0 { rate / overall } else { 0.0 },
            }
        })
        .collect();
    SegmentationCalibration {
        classes: labels.names.clone(),
        cooccurrence,
        held_out,
        tracks: used_tracks,
        agreement_rate: if pairs == 0 { 0.0 } else { agreeing as f64 / pairs as f64 },
        keypoints,
        keypoints_on_points,
        dynamic_classes,
    }
}

/// The label with the most votes when no other has as many.
fn strict_majority(counts: &[u64]) -> Option<usize> {
    let (best, &most) = counts.iter().enumerate().max_by_key(|&(l, &c)| (c, std::cmp::Reverse(l)))?;
    (most > 0 && counts.iter().filter(|&&c| c == most).count() == 1).then_some(best)
}

/// The depth network's behaviour on the map's images.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DepthCalibration {
    /// Per image with enough points, (image name, Spearman rank correlation of the
    /// network's depth at the points' keypoints with their true depths).
    pub rank_correlation: Vec<(String, f64)>,
    pub median_rank_correlation: f64,
    /// Quantiles 0, 1, ..., 100 % of the adaptive ordinal cost (Eq. 4, normalised by its
    /// mean per image) of the true matches: each keypoint of an image with its 3D point.
    pub true_match_cost_percentiles: Vec<f64>,
    /// True matches the percentiles are over.
    pub true_matches: usize,
}

/// Fewest points an image needs for its rank correlation and costs to count.
pub const MIN_POINTS_PER_IMAGE: usize = 20;

impl DepthCalibration {
    /// The cost that `quantile` (0-1) of the true matches stay under (linear between the
    /// stored percentiles).
    pub fn true_match_cost_quantile(&self, quantile: f64) -> f64 {
        let p = &self.true_match_cost_percentiles;
        if p.is_empty() {
            return f64::NAN;
        }
        let at = quantile.clamp(0.0, 1.0) * (p.len() - 1) as f64;
        let (i, t) = (at.floor() as usize, at.fract());
        if i + 1 < p.len() {
            p[i] * (1.0 - t) + p[i + 1] * t
        } else {
            p[i]
        }
    }
}

/// Measures the depth network on the map: per image, (its name, the true depths of its
/// points in its camera, the network's depths at their keypoints). `None` when no image
/// has [`MIN_POINTS_PER_IMAGE`] points.
pub fn measure_depth(images: &[(String, Vec<f64>, Vec<f64>)]) -> Option<DepthCalibration> {
    let mut rank_correlation = Vec::new();
    let mut costs = Vec::new();
    for (name, true_depths, predicted) in images {
        if true_depths.len() < MIN_POINTS_PER_IMAGE || true_depths.len() != predicted.len() {
            continue;
        }
        rank_correlation.push((name.clone(), spearman(true_depths, predicted)));
        costs.extend(adaptive_ordinal_cost(true_depths, predicted));
    }
    if rank_correlation.is_empty() {
        return None;
    }
    costs.sort_by(f64::total_cmp);
    let true_match_cost_percentiles = (0..=100).map(|p| costs[((p as f64 / 100.0) * (costs.len() - 1) as f64).round() as usize]).collect();
    let median_rank_correlation = crate::evaluation::median(rank_correlation.iter().map(|(_, r)| *r).collect());
    Some(DepthCalibration { rank_correlation, median_rank_correlation, true_match_cost_percentiles, true_matches: costs.len() })
}

/// Spearman's rank correlation (ties take their mean rank); 0 when either side is
/// constant.
pub fn spearman(a: &[f64], b: &[f64]) -> f64 {
    let (ra, rb) = (mean_ranks(a), mean_ranks(b));
    let n = ra.len() as f64;
    let mean = (n - 1.0) / 2.0;
    let (mut cov, mut va, mut vb) = (0.0, 0.0, 0.0);
    for (x, y) in ra.iter().zip(&rb) {
        cov += (x - mean) * (y - mean);
        va += (x - mean) * (x - mean);
        vb += (y - mean) * (y - mean);
    }
    if va <= 0.0 || vb <= 0.0 {
        0.0
    } else {
        cov / (va * vb).sqrt()
    }
}

fn mean_ranks(v: &[f64]) -> Vec<f64> {
    let mut order: Vec<usize> = (0..v.len()).collect();
    order.sort_by(|&i, &j| v[i].total_cmp(&v[j]));
    let mut ranks = vec![0.0; v.len()];
    let mut start = 0;
    while start < order.len() {
        let mut end = start + 1;
        while end < order.len() && v[order[end]] == v[order[start]] {
            end += 1;
        }
        let rank = (start + end - 1) as f64 / 2.0;
        order[start..end].iter().for_each(|&i| ranks[i] = rank);
        start = end;
    }
    ranks
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn label_set(n: usize, dynamic: &[usize]) -> LabelSet {
        LabelSet { names: (0..n).map(|i| format!("class{i}")).collect(), dynamic: (0..n).map(|i| dynamic.contains(&i)).collect() }
    }

    /// Draws a label from row `row` of a confusion matrix.
    fn draw(rng: &mut impl Rng, row: &[f64]) -> u8 {
        let mut u: f64 = rng.random();
        for (l, &p) in row.iter().enumerate() {
            if u < p {
                return l as u8;
            }
            u -= p;
        }
        (row.len() - 1) as u8
    }

    /// Tracks of 2-8 views of points of known classes, each view labelled through a known
    /// confusion: the measured confusion is the co-occurrence that confusion implies
    /// (sum over true classes t of W_t K[t][a] K[t][b], W_t the view pairs of class t),
    /// and the held-out statistic recovers K where majorities are reliable.
    #[test]
    fn the_measured_confusion_is_the_one_the_labels_were_drawn_from() {
        let k = [[0.80, 0.15, 0.05, 0.0], [0.10, 0.90, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.30, 0.0, 0.70]];
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut tracks = Vec::new();
        let mut pair_weight = [0.0f64; 4];
        for p in 0..40_000 {
            let t = p % 4;
            let views = rng.random_range(2..=8usize);
            pair_weight[t] += (views * (views - 1)) as f64;
            tracks.push((0..views).map(|_| draw(&mut rng, &k[t])).collect::<Vec<u8>>());
        }
        let measured = measure_segmentation(&label_set(4, &[]), &tracks, &[]);
        let confusion = measured.confusion();
        for a in 0..4 {
            let denominator: f64 = (0..4).map(|t| pair_weight[t] * k[t][a]).sum();
            for b in 0..4 {
                let truth = (0..4).map(|t| pair_weight[t] * k[t][a] * k[t][b]).sum::<f64>() / denominator;
                assert!((confusion[a][b] - truth).abs() < 0.02, "confusion[{a}][{b}] = {:.3}, truth {truth:.3}", confusion[a][b]);
            }
        }
        // Class 2 is never confused: a view of a class-2 point is class 2.
        assert!(measured.compatibility(2, 2).unwrap() > 0.99 && measured.compatibility(2, 0).unwrap() < 0.01);
        // Class 3 is seen as 1 in 30 % of views: the pair is one physical point often.
        assert!((measured.compatibility(3, 1).unwrap() - 0.3).abs() < 0.05);
        assert!(measured.compatibility(1, 2).unwrap() < 0.01);
        assert!(measured.agreement_rate > 0.6 && measured.agreement_rate < 0.9);
    }

    #[test]
    fn compatibility_falls_back_to_agreement_on_labels_the_map_has_not_seen() {
        let measured = measure_segmentation(&label_set(3, &[]), &[vec![0, 0, 0]], &[]);
        assert_eq!(measured.compatibility(1, 1), Some(1.0));
        assert_eq!(measured.compatibility(1, 2), Some(0.0));
        assert_eq!(measured.compatibility(0, 0), Some(1.0));
        assert_eq!(measured.compatibility(7, 0), None);
    }

    /// A class whose keypoints never make 3D points moves; one whose keypoints make them as
    /// often as the others is on static structure.
    #[test]
    fn dynamic_classes_are_measured_against_the_overall_rate() {
        let labels = [0u8, 0, 1, 1, 2, 2, 2, 2];
        let on_point = vec![true, false, false, false, true, false, true, false];
        let measured = measure_segmentation(&label_set(3, &[1, 2]), &[], &[ImageKeypointLabels { labels: &labels, on_point }]);
        assert_eq!(measured.dynamic_classes.len(), 2);
        let (moving, on_static) = (&measured.dynamic_classes[0], &measured.dynamic_classes[1]);
        assert_eq!((moving.label, moving.keypoints, moving.on_points, moving.relative_rate), (1, 2, 0, 0.0));
        assert_eq!((on_static.label, on_static.keypoints, on_static.on_points), (2, 4, 2));
        assert!((on_static.relative_rate - (0.5 / (3.0 / 8.0))).abs() < 1e-12);
    }

    #[test]
    fn depth_calibration_reports_rank_agreement_and_the_cost_distribution() {
        let truth: Vec<f64> = (0..50).map(|i| 1.0 + i as f64).collect();
        let inverse: Vec<f64> = truth.iter().map(|d| 1.0 / d).collect();
        let monotone: Vec<f64> = truth.iter().map(|d| d.sqrt()).collect();
        let measured = measure_depth(&[("good".into(), truth.clone(), monotone), ("reversed".into(), truth.clone(), inverse), ("few".into(), vec![1.0; 5], vec![1.0; 5])]).unwrap();
        assert_eq!(measured.rank_correlation.len(), 2);
        assert!((measured.rank_correlation[0].1 - 1.0).abs() < 1e-12 && (measured.rank_correlation[1].1 + 1.0).abs() < 1e-12);
        assert_eq!(measured.true_matches, 100);
        // The agreeing image's costs are all 0, the reversed one's average 1.
        assert_eq!(measured.true_match_cost_percentiles[0], 0.0);
        assert!(measured.true_match_cost_quantile(0.25) == 0.0 && measured.true_match_cost_quantile(1.0) > 1.0);
        assert!(measure_depth(&[("few".into(), vec![1.0; 5], vec![1.0; 5])]).is_none());
    }

    #[test]
    fn spearman_takes_mean_ranks_for_ties() {
        assert!((spearman(&[1.0, 2.0, 3.0, 4.0], &[10.0, 20.0, 30.0, 40.0]) - 1.0).abs() < 1e-12);
        assert!((spearman(&[1.0, 2.0, 2.0, 3.0], &[1.0, 2.0, 2.0, 3.0]) - 1.0).abs() < 1e-12);
        assert_eq!(spearman(&[1.0, 1.0, 1.0], &[1.0, 2.0, 3.0]), 0.0);
    }
}
