//! Retrieval and the candidates it gives: the database images most similar to the query
//! by global descriptor, matched to the query, and re-ranked by the semantic consistency
//! weight (SCW, Eq. 1) with a homography check.

use super::networks::NetworkOutputs;
use super::stages::{select_candidates, semantic_consistency_weight};
use super::{LocalizerConfig, MapIndex};
use crate::estimators::{estimate_homography, RansacOptions};
use crate::matching::{match_feature_sets, Match, MatchOptions};
use crate::retrieval::top_k_cosine;
use crate::semantics::UNLABELED;
use crate::{Error, Result};

/// Homography RANSAC iterations of the SCW check.
const HOMOGRAPHY_MAX_ITERATIONS: usize = 2000;

/// The `top_k` database images most similar to the query, with their cosine similarity:
/// by the global descriptor model's output, else by VLAD over the first extractor.
pub fn retrieve(map: &MapIndex, outputs: &NetworkOutputs, top_k: usize) -> Result<Vec<(usize, f32)>> {
    let query_global = match (&outputs.global, &map.codebook) {
        (Some(v), _) => v.clone(),
        (None, Some(cb)) => cb.describe(&outputs.features[0].descriptors),
        (None, None) => return Err(Error::Invalid("the map has no global descriptors and no global model is configured".into())),
    };
    Ok(top_k_cosine(&query_global, &map.global_matrix, top_k))
}

/// One retrieved database image matched to the query.
#[derive(Clone, Debug)]
pub struct CandidateMatches {
    /// Index of the database image.
    pub image: usize,
    pub global_score: f32,
    /// Mutual nearest-neighbour matches per extractor (query keypoint, database keypoint).
    pub per_extractor: Vec<Vec<Match>>,
    pub matches: usize,
    /// Eq. 1: homography inliers S_c, same-label matches S_f, and S_R.
    pub s_c: usize,
    pub s_f: usize,
    pub s_r: f64,
}

/// Matches the query to each retrieved image with the first `extractors` extractors, and
/// scores each candidate by SCW (Eq. 1).
pub fn match_candidates(map: &MapIndex, outputs: &NetworkOutputs, retrieved: &[(usize, f32)], extractors: usize, config: &LocalizerConfig) -> Vec<CandidateMatches> {
    let (features, labels) = (&outputs.features, &outputs.labels);
    retrieved
        .iter()
        .map(|&(image, global_score)| {
            let db = &map.bundle.images[image];
            let (mut src, mut dst, mut same_label) = (Vec::new(), Vec::new(), 0);
            let mut per_extractor = Vec::with_capacity(extractors);
            for x in 0..extractors {
                let m = match_feature_sets(&features[x], &db.features[x].features, &MatchOptions::default());
                for mm in &m {
                    let q = features[x].keypoints[mm.query as usize];
                    let d = db.features[x].features.keypoints[mm.train as usize];
                    src.push((q.x as f64, q.y as f64));
                    dst.push((d.x as f64, d.y as f64));
                    let (lq, ld) = (labels[x][mm.query as usize], db.features[x].labels[mm.train as usize]);
                    same_label += (lq != UNLABELED && lq == ld) as usize;
                }
                per_extractor.push(m);
            }
            let opts = RansacOptions { max_error_px: config.homography_threshold_px, seed: config.seed, max_iterations: HOMOGRAPHY_MAX_ITERATIONS, ..Default::default() };
            let s_c = estimate_homography(&src, &dst, &opts).map(|r| r.num_inliers).unwrap_or(0);
            let s_r = semantic_consistency_weight(s_c, same_label, config.scw_alpha1, config.scw_alpha2);
            CandidateMatches { image, global_score, per_extractor, matches: src.len(), s_c, s_f: same_label, s_r }
        })
        .collect()
}

/// The candidates kept (indices into `candidates`, best first): by S_R with SCW, else the
/// first `scw_keep` in retrieval order.
pub fn rank_candidates(candidates: &[CandidateMatches], with_scw: bool, config: &LocalizerConfig) -> Vec<usize> {
    let weights: Vec<f64> = candidates.iter().map(|c| c.s_r).collect();
    if with_scw {
        select_candidates(&weights, config.scw_keep, config.scw_min_ratio)
    } else {
        (0..candidates.len()).take(config.scw_keep).collect()
    }
}
