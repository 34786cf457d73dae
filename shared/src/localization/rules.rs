//! How SCC and DCV decide against one map: the paper's plain rules, or rules calibrated
//! by the map's own measurement of its networks ([`crate::network_calibration`]).
//!
//! - SCC, plain (paper Sec. 2.3): a query keypoint on a dynamic class goes, and so does a
//!   match whose query label differs from the 3D point's majority label. Calibrated: a
//!   dynamic class goes only when the map does not see it on its (static, multi-view) 3D
//!   points, and a label pair is rejected only where the map shows that a new view of a
//!   point with that map label carries that query label much less often than a view of
//!   any point does (the likelihood ratio of a right match against a wrong one).
//! - DCV, plain: matches whose normalised adaptive ordinal cost (Eq. 4) exceeds a fixed
//!   threshold are flagged. Calibrated: the threshold is the cost that a chosen share of
//!   the map's true matches stay under, and DCV stands aside when the network's depth
//!   order does not agree with the true depths of the map's points.
//!
//! Both sets of rules are built once per map; the report carries them with the statistic
//! behind each decision.

use serde::{Deserialize, Serialize};

use super::LocalizerConfig;
use crate::network_calibration::NetworkCalibration;
use crate::semantics::{LabelSet, UNLABELED};

/// Which rules SCC or DCV follows (`--set semantic_rules=plain`, `depth_rules=plain`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RuleSource {
    /// Calibrated by the map (the paper's rule where the map has no calibration).
    #[default]
    Calibrated,
    /// The paper's rule as written.
    Plain,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SccVerdict {
    Keep,
    /// Kept by the calibrated rules where the paper's plain ones would remove it: a
    /// dynamic class that the map sees on its 3D points, or labels that differ but that
    /// the map shows go together.
    KeptByMap,
    /// The query keypoint lies on a dynamic class (people, vehicles) that the rules remove.
    Dynamic,
    /// The query keypoint's label is not one that the 3D point's label goes with.
    LabelMismatch,
}

/// The rules of SCC for one map.
#[derive(Clone, Debug)]
pub struct SemanticRules {
    /// Per class: query keypoints with this label are removed as dynamic; and the label
    /// set's dynamic classes (what the plain rules remove).
    remove_dynamic: Vec<bool>,
    plain_dynamic: Vec<bool>,
    /// `compatible[map label][query label]`: a match with these labels is kept.
    compatible: Vec<Vec<bool>>,
    pub report: SemanticRulesReport,
}

/// What SCC decides with, for the report.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct SemanticRulesReport {
    /// `calibrated`, or `plain` (asked for, or the map has no segmentation calibration:
    /// then `reason` says so).
    pub rules: String,
    pub reason: Option<String>,
    /// Dynamic classes whose query keypoints are removed, and those kept because the map
    /// sees them on its 3D points, each with its rate relative to all keypoints.
    pub dynamic_removed: Vec<(String, f64)>,
    pub dynamic_kept: Vec<(String, f64)>,
    /// The smallest likelihood ratio (how much likelier the query's label is on a new
    /// view of a point with the map's label than on any view) with which a pair of
    /// different labels is kept.
    pub min_likelihood_ratio: Option<f64>,
    /// Pairs of different labels (map label, query label) that are kept, with their
    /// likelihood ratio.
    pub compatible_pairs: Vec<(String, String, f64)>,
}

impl SemanticRules {
    /// The paper's rule: every dynamic class goes, labels must be equal.
    pub fn plain(labels: &LabelSet, reason: Option<String>) -> Self {
        let n = labels.names.len();
        let report = SemanticRulesReport {
            rules: "plain".into(),
            reason,
            dynamic_removed: (0..n).filter(|&l| labels.dynamic[l]).map(|l| (labels.names[l].clone(), f64::NAN)).collect(),
            ..Default::default()
        };
        SemanticRules { remove_dynamic: labels.dynamic.clone(), plain_dynamic: labels.dynamic.clone(), compatible: (0..n).map(|m| (0..n).map(|q| m == q).collect()).collect(), report }
    }

    /// The rules for `labels` with `source` and the map's `calibration`.
    pub fn for_map(labels: &LabelSet, calibration: &NetworkCalibration, source: RuleSource, config: &LocalizerConfig) -> Self {
        let Some(measured) = calibration.segmentation.as_ref().filter(|s| s.classes == labels.names) else {
            let reason = (source == RuleSource::Calibrated).then(|| "the map has no measurement of its segmentation model".to_string());
            return Self::plain(labels, reason);
        };
        if source == RuleSource::Plain {
            return Self::plain(labels, None);
        }
        let n = labels.names.len();
        let mut report = SemanticRulesReport { rules: "calibrated".into(), min_likelihood_ratio: Some(config.scc_min_likelihood_ratio), ..Default::default() };
        let mut remove_dynamic = vec![false; n];
        for d in &measured.dynamic_classes {
            let (l, entry) = (d.label as usize, (d.name.clone(), d.relative_rate));
            if l < n && d.relative_rate < config.scc_dynamic_max_relative_rate {
                remove_dynamic[l] = true;
                report.dynamic_removed.push(entry);
            } else {
                report.dynamic_kept.push(entry);
            }
        }
        let mut compatible = vec![vec![false; n]; n];
        for (m, row) in compatible.iter_mut().enumerate() {
            for (q, slot) in row.iter_mut().enumerate() {
                let c = measured.likelihood_ratio(m as u8, q as u8).unwrap_or(0.0);
                *slot = m == q || c >= config.scc_min_likelihood_ratio;
                if m != q && *slot {
                    report.compatible_pairs.push((labels.names[m].clone(), labels.names[q].clone(), c));
                }
            }
        }
        SemanticRules { remove_dynamic, plain_dynamic: labels.dynamic.clone(), compatible, report }
    }

    /// Whether these rules take `label` for an object that moves (its keypoints removed).
    pub fn removes_dynamic(&self, label: u8) -> bool {
        self.remove_dynamic.get(label as usize).copied().unwrap_or(false)
    }

    /// SCC for one match (query keypoint label, 3D point label). Unlabelled keypoints or
    /// points are kept (nothing to compare).
    pub fn check(&self, query_label: u8, point_label: u8) -> SccVerdict {
        if query_label == UNLABELED {
            return SccVerdict::Keep;
        }
        if self.removes_dynamic(query_label) {
            return SccVerdict::Dynamic;
        }
        let plain_dynamic = self.plain_dynamic.get(query_label as usize).copied().unwrap_or(false);
        if point_label == UNLABELED {
            return if plain_dynamic { SccVerdict::KeptByMap } else { SccVerdict::Keep };
        }
        match self.compatible.get(point_label as usize).and_then(|row| row.get(query_label as usize)) {
            Some(false) => SccVerdict::LabelMismatch,
            Some(true) if plain_dynamic || point_label != query_label => SccVerdict::KeptByMap,
            _ => SccVerdict::Keep,
        }
    }

    /// The verdict keeps the match.
    pub fn keeps(verdict: SccVerdict) -> bool {
        matches!(verdict, SccVerdict::Keep | SccVerdict::KeptByMap)
    }
}

/// The rules of DCV for one map.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct DepthRules {
    /// `calibrated` or `plain` (asked for, or the map has no depth calibration: `reason`).
    pub rules: String,
    pub reason: Option<String>,
    /// DCV runs (it stands aside when the network's depth order disagrees with the map's).
    pub active: bool,
    /// Matches whose normalised cost exceeds this are flagged.
    pub threshold: f64,
    /// The share of the map's true matches under the threshold, and the network's median
    /// rank correlation with the map's depths (calibrated rules).
    pub true_matches_under_threshold: Option<f64>,
    pub median_rank_correlation: Option<f64>,
}

impl DepthRules {
    pub fn for_map(calibration: &NetworkCalibration, source: RuleSource, config: &LocalizerConfig) -> Self {
        let plain = |reason: Option<String>| DepthRules { rules: "plain".into(), reason, active: true, threshold: config.dcv_threshold, ..Default::default() };
        let Some(measured) = &calibration.depth else {
            return plain((source == RuleSource::Calibrated).then(|| "the map has no measurement of its depth network".into()));
        };
        if source == RuleSource::Plain {
            return plain(None);
        }
        let rho = measured.median_rank_correlation;
        let threshold = measured.true_match_cost_quantile(config.dcv_true_match_quantile);
        let agrees = rho >= config.dcv_min_rank_correlation;
        DepthRules {
            rules: "calibrated".into(),
            reason: (!agrees).then(|| format!("the depth network's order agrees with the map's depths by rank correlation {rho:.2} only (at least {} needed)", config.dcv_min_rank_correlation)),
            active: agrees && threshold.is_finite(),
            threshold,
            true_matches_under_threshold: Some(config.dcv_true_match_quantile),
            median_rank_correlation: Some(rho),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::network_calibration::{measure_segmentation, DepthCalibration, ImageKeypointLabels};

    fn labels() -> LabelSet {
        LabelSet { names: vec!["road".into(), "building".into(), "person".into(), "car".into()], dynamic: vec![false, false, true, true] }
    }

    #[test]
    fn plain_scc_drops_dynamic_and_inconsistent_matches() {
        let rules = SemanticRules::plain(&labels(), None);
        assert_eq!(rules.check(1, 1), SccVerdict::Keep);
        assert_eq!(rules.check(1, 0), SccVerdict::LabelMismatch);
        assert_eq!(rules.check(2, 2), SccVerdict::Dynamic);
        assert_eq!(rules.check(UNLABELED, 0), SccVerdict::Keep);
        assert_eq!(rules.check(0, UNLABELED), SccVerdict::Keep);
    }

    /// A map whose model calls a third of the building's views "person", and whose cars
    /// never make 3D points: the calibrated rules keep building/person matches and person
    /// keypoints (the map sees "person" on static points), still remove car keypoints and
    /// reject road/building.
    #[test]
    fn calibrated_scc_follows_the_maps_confusion() {
        let mut tracks = Vec::new();
        for p in 0..3000 {
            tracks.push(match p % 3 {
                0 => vec![0, 0, 0, 0],
                _ => vec![1, 1, 2, 1, 2, 1],
            });
        }
        let image_labels: Vec<u8> = [vec![0u8; 100], vec![1; 100], vec![2; 50], vec![3; 50]].concat();
        let on_point: Vec<bool> = image_labels.iter().map(|&l| l != 3).collect();
        let calibration = NetworkCalibration { segmentation: Some(measure_segmentation(&labels(), &tracks, &[ImageKeypointLabels { labels: &image_labels, on_point }])), depth: None };
        let config = LocalizerConfig::default();
        let rules = SemanticRules::for_map(&labels(), &calibration, RuleSource::Calibrated, &config);
        assert_eq!(rules.report.rules, "calibrated");
        assert_eq!(rules.check(2, 1), SccVerdict::KeptByMap, "a 'person' view of a building point");
        assert_eq!(rules.check(1, 1), SccVerdict::Keep);
        assert_eq!(rules.check(0, 1), SccVerdict::LabelMismatch, "road is never seen on a building point");
        assert_eq!(rules.check(3, 3), SccVerdict::Dynamic, "cars never make 3D points: they move");
        assert_eq!(rules.report.dynamic_removed.iter().map(|d| d.0.as_str()).collect::<Vec<_>>(), vec!["car"]);
        assert_eq!(rules.report.dynamic_kept.iter().map(|d| d.0.as_str()).collect::<Vec<_>>(), vec!["person"]);
        // The plain rules on the same map, when asked for.
        let plain = SemanticRules::for_map(&labels(), &calibration, RuleSource::Plain, &config);
        assert_eq!((plain.check(2, 1), plain.check(1, 2)), (SccVerdict::Dynamic, SccVerdict::LabelMismatch));
        // No calibration: the plain rules, with the reason.
        let none = SemanticRules::for_map(&labels(), &NetworkCalibration::default(), RuleSource::Calibrated, &config);
        assert!(none.report.reason.is_some() && none.check(1, 2) == SccVerdict::LabelMismatch);
    }

    #[test]
    fn calibrated_dcv_takes_the_maps_threshold_and_stands_aside_for_a_disagreeing_network() {
        let config = LocalizerConfig::default();
        let depth = |rho: f64| NetworkCalibration {
            segmentation: None,
            depth: Some(DepthCalibration { rank_correlation: vec![("a".into(), rho)], median_rank_correlation: rho, true_match_cost_percentiles: (0..=100).map(|p| p as f64 / 20.0).collect(), true_matches: 101 }),
        };
        let rules = DepthRules::for_map(&depth(0.8), RuleSource::Calibrated, &config);
        assert!(rules.active);
        assert!((rules.threshold - config.dcv_true_match_quantile * 5.0).abs() < 1e-9);
        let aside = DepthRules::for_map(&depth(0.1), RuleSource::Calibrated, &config);
        assert!(!aside.active && aside.reason.is_some());
        let plain = DepthRules::for_map(&depth(0.1), RuleSource::Plain, &config);
        assert!(plain.active && plain.threshold == config.dcv_threshold);
    }
}
