//! What a query's localization reports: per candidate, per filter and per stage, so that
//! a person can see why a query was or was not localized.

use std::collections::BTreeMap;

use serde::Serialize;

use super::Correspondence;
use crate::depth::DepthMap;
use crate::features::FeatureSet;
use crate::localization::stages::SccVerdict;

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
    pub pose_inliers: Option<usize>,
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct MatchCounts {
    /// 2D-3D matches per extractor before SCC.
    pub per_extractor: BTreeMap<String, usize>,
    pub before_scc: usize,
    pub scc_dynamic: usize,
    pub scc_label_mismatch: usize,
    pub after_scc: usize,
    /// Unique (extractor, query keypoint, 3D point) matches of the candidates left after clustering.
    pub pooled: usize,
    pub ransac_inliers: usize,
    pub dcv_removed: usize,
    pub dcv_kept_removal: bool,
    pub final_inliers: usize,
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct QueryReport {
    pub name: String,
    pub localized: bool,
    pub failure: Option<String>,
    pub pose: Option<[f64; 7]>,
    pub focal_px: f64,
    pub focal_source: String,
    pub candidates: Vec<CandidateReport>,
    pub counts: MatchCounts,
    pub mean_reprojection_error_px: Option<f64>,
    pub timings_ms: BTreeMap<String, f64>,
    /// Every network output came from the cache (`--cache`): the network timings are
    /// lookups, not inference.
    pub networks_cached: bool,
}

/// What the visualisations need besides the report.
#[derive(Default)]
pub struct QueryDetails {
    pub features: Vec<FeatureSet>,
    /// Best kept candidate's image index, and (query keypoint, db keypoint, extractor, SCC verdict).
    pub best_candidate: Option<usize>,
    pub best_matches: Vec<(usize, usize, usize, SccVerdict)>,
    /// Final inliers with DCV cost (normalised), when DCV ran.
    pub dcv: Vec<(Correspondence, f64, bool)>,
    pub depth: Option<DepthMap>,
}

