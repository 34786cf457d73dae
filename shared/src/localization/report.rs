//! What a query's localization reports: per candidate, per filter and per stage, so that
//! a person can see why a query was or was not localized.

use std::collections::BTreeMap;

use serde::Serialize;

use super::candidates::CandidateMatches;
use super::correspondences::Correspondences;
use super::Correspondence;
use crate::bundle::{MapCatalog, ModelRecord};
use crate::depth::DepthMap;
use crate::features::FeatureSet;
use super::rules::{DepthRules, SccVerdict, SemanticRulesReport};

#[derive(Clone, Debug, Default, Serialize)]
pub struct CandidateReport {
    pub image: String,
    pub global_score: f32,
    pub matches: usize,
    pub s_c: usize,
    pub s_f: usize,
    pub s_r: f64,
    pub kept: bool,
    /// Why a candidate was not used ("scw", "cluster", "no 3D matches", ...).
    pub rejected_by: Option<String>,
    pub matches_2d3d: usize,
    /// Inliers of the candidate's own pose (for clustering and DCV).
    pub pose_inliers: Option<usize>,
    /// DCV with that pose: matches flagged, and removed (flagged less those the
    /// geometry kept).
    pub dcv_flagged: usize,
    pub dcv_removed: usize,
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct MatchCounts {
    /// 2D-3D matches per extractor before SCC.
    pub per_extractor: BTreeMap<String, usize>,
    pub before_scc: usize,
    pub scc_dynamic: usize,
    pub scc_label_mismatch: usize,
    /// Kept by the calibrated rules where the plain ones would remove: query keypoints on
    /// a dynamic class that the map sees on its 3D points, and matches of different
    /// labels that the map shows go together.
    pub scc_dynamic_kept: usize,
    pub scc_compatible_kept: usize,
    pub after_scc: usize,
    /// DCV over the candidates that go on: matches flagged, and removed.
    pub dcv_flagged: usize,
    pub dcv_removed: usize,
    /// Unique (extractor, query keypoint, 3D point) matches of the candidates left after
    /// clustering and DCV.
    pub pooled: usize,
    pub ransac_inliers: usize,
    pub final_inliers: usize,
    /// The featuremetric refinement (when on): final inliers whose query keypoint it
    /// moved, and their median move in original pixels.
    pub featuremetric_moved: usize,
    pub featuremetric_median_shift_px: f64,
    /// The keypoint-ray refinement (when on): final inliers whose query keypoint it moved,
    /// and their median move in original pixels.
    pub keypoint_ray_moved: usize,
    pub keypoint_ray_median_shift_px: f64,
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct QueryReport {
    pub name: String,
    pub localized: bool,
    pub failure: Option<String>,
    pub pose: Option<[f64; 7]>,
    pub focal_px: f64,
    /// Where the camera came from: `file` (as given), `map` (the map's calibration of the
    /// camera the EXIF names), `exif` or `default` (a guess, used as is when the search is
    /// off), `estimated` (focal and distortion searched from that guess), `refined` (a
    /// given focal moved within `focal_tolerance`).
    pub focal_source: String,
    /// The camera the pose was found with, as an intrinsics line.
    pub camera: String,
    pub candidates: Vec<CandidateReport>,
    pub counts: MatchCounts,
    /// The rules SCC and DCV decided with (absent for a stage switched off).
    pub rules: RulesReport,
    pub mean_reprojection_error_px: Option<f64>,
    pub timings_ms: BTreeMap<String, f64>,
    /// Every network output came from the cache (`--cache`): the network timings are
    /// lookups, not inference.
    pub networks_cached: bool,
    /// The networks that described the query, each with the variant that ran.
    pub networks: Vec<ModelRecord>,
    /// The local feature extractors whose matches were used (among the map's), and why
    /// they are not the ones the settings asked for, when they are not.
    pub extractors: Vec<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub extractor_note: Option<String>,
    /// The position prior retrieval kept to, when one was given.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub prior: Option<PriorReport>,
    /// Why a GPS fix the query came with was not used.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub prior_note: Option<String>,
}

/// A position prior and what it left to retrieval.
#[derive(Clone, Debug, Serialize)]
pub struct PriorReport {
    /// As given: `X,Y,R` (horizontal) or `X,Y,Z,R`, in the map's frame.
    pub near: String,
    pub horizontal: bool,
    /// Map images with their camera within it: retrieval chose among these.
    pub images_within: usize,
    /// What said where the query was: given, its EXIF GPS fix or the browser's
    /// geolocation (with the fix).
    pub source: super::PriorSource,
}

/// SCC's and DCV's rules for this map, with the statistics behind them.
#[derive(Clone, Debug, Default, Serialize)]
pub struct RulesReport {
    pub scc: Option<SemanticRulesReport>,
    pub dcv: Option<DepthRules>,
}

/// What the visualisations need besides the report.
#[derive(Default)]
pub struct QueryDetails {
    pub features: Vec<FeatureSet>,
    /// The map's extractor each of `features` was matched against.
    pub map_extractors: Vec<usize>,
    /// Best kept candidate's image index, and (query keypoint, db keypoint, extractor, SCC verdict).
    pub best_candidate: Option<usize>,
    pub best_matches: Vec<(usize, usize, usize, SccVerdict)>,
    /// The correspondences DCV checked, with their normalised cost and whether they were kept.
    pub dcv: Vec<(Correspondence, f64, bool)>,
    pub depth: Option<DepthMap>,
}


/// The report of each retrieved candidate after SCW: `kept` went on, the others were
/// left out by SCW.
pub fn candidate_reports(bundle: &MapCatalog, matched: &[CandidateMatches], kept: &[usize]) -> Vec<CandidateReport> {
    matched
        .iter()
        .enumerate()
        .map(|(i, c)| {
            let kept = kept.contains(&i);
            let rejected_by = (!kept).then(|| "scw".to_string());
            let image = bundle.images[c.image].name.clone();
            CandidateReport { image, global_score: c.global_score, matches: c.matches, s_c: c.s_c, s_f: c.s_f, s_r: c.s_r, kept, rejected_by, ..Default::default() }
        })
        .collect()
}

impl MatchCounts {
    /// The 2D-3D matches before and after SCC, and what SCC removed.
    pub fn record_scc(&mut self, found: &Correspondences) {
        self.per_extractor = found.per_extractor.clone();
        (self.before_scc, self.scc_dynamic, self.scc_label_mismatch) = (found.before_scc, found.scc_dynamic, found.scc_label_mismatch);
        (self.scc_dynamic_kept, self.scc_compatible_kept) = (found.scc_dynamic_kept, found.scc_compatible_kept);
        self.after_scc = found.per_candidate.iter().map(Vec::len).sum();
    }
}
