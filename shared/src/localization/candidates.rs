//! Retrieval and the candidates it gives: the database images most similar to the query
//! by global descriptor, matched to the query, and re-ranked by the semantic consistency
//! weight (SCW, Eq. 1) with a homography check.

use super::networks::{NetworkOutputs, QueryModels};
use super::stages::{select_candidates, semantic_consistency_weight};
use super::{LocalizerConfig, MapIndex};
use crate::bundle::ImageData;
use std::sync::Arc;
use crate::estimators::{estimate_homography, RansacOptions};
use crate::features::FeatureSet;
use crate::matching::{match_feature_sets, Match, MatchOptions};
use crate::retrieval::index::rerank;
use crate::retrieval::{top_k_cosine, top_k_cosine_among};
use crate::semantics::UNLABELED;
use crate::{Error, Result};

/// Homography RANSAC iterations of the SCW check.
const HOMOGRAPHY_MAX_ITERATIONS: usize = 2000;

/// The `top_k` database images most similar to the query, with their cosine similarity:
/// by the global descriptor model's output, else by VLAD over the codebook's extractor;
/// among the images `among` only when given (a position prior's). A map opened with its
/// sign codes ranks the `shortlist` nearest by code by their descriptors.
pub fn retrieve(map: &MapIndex, outputs: &NetworkOutputs, top_k: usize, shortlist: usize, among: Option<&[usize]>) -> Result<Vec<(usize, f32)>> {
    let query_global = match (&outputs.global, &map.codebook, &map.catalog.codebook) {
        (Some(v), _, _) => v.clone(),
        (None, Some(cb), Some(record)) => {
            let set = outputs.features.iter().chain(&outputs.retrieval_features).find(|f| f.extractor == record.extractor);
            let set = set.ok_or_else(|| Error::Invalid(format!("VLAD retrieval needs the features of {}, which the query did not compute", record.extractor)))?;
            cb.describe(&set.descriptors)
        }
        _ => return Err(Error::Invalid("the map has no global descriptors and no global model is configured".into())),
    };
    if let Some(codes) = &map.catalog.retrieval_codes {
        // The codes shortlist; the shortlisted images' descriptors decide.
        let shortlist = codes.shortlist(&query_global, shortlist.max(top_k), among)?;
        return Ok(rerank(&query_global, &map.features.global_descriptors(&shortlist, codes.dim())?, top_k));
    }
    Ok(match among {
        Some(rows) => top_k_cosine_among(&query_global, &map.global_matrix, rows, top_k),
        None => top_k_cosine(&query_global, &map.global_matrix, top_k),
    })
}

/// One retrieved database image matched to the query.
#[derive(Clone, Debug)]
pub struct CandidateMatches {
    /// Index of the database image.
    pub image: usize,
    /// Its features and their 3D points, as read from the map.
    pub data: Arc<ImageData>,
    pub global_score: f32,
    /// Mutual nearest-neighbour matches per extractor (query keypoint, database keypoint).
    pub per_extractor: Vec<Vec<Match>>,
    pub matches: usize,
    /// Eq. 1: homography inliers S_c, same-label matches S_f, and S_R.
    pub s_c: usize,
    pub s_f: usize,
    pub s_r: f64,
}

/// The SCW terms of one query-database pair (Eq. 1).
#[derive(Clone, Debug, PartialEq)]
pub struct PairScores {
    /// Mutual nearest-neighbour matches per extractor (query keypoint, database keypoint).
    pub per_extractor: Vec<Vec<Match>>,
    pub matches: usize,
    /// Homography inliers S_c (transfer error within `homography_threshold_px`, in the
    /// database image's pixels), matches with one semantic label on both sides S_f, S_R.
    pub s_c: usize,
    pub s_f: usize,
    pub s_r: f64,
}

/// Matches the query's feature sets to a database image's (one pair of sets per
/// extractor, with the label of every keypoint; each extractor's descriptors matched
/// with its `options`) and scores the pair by SCW (Eq. 1).
pub fn score_pair(query: &[(&FeatureSet, &[u8])], database: &[(&FeatureSet, &[u8])], options: &[MatchOptions], homography_threshold_px: f64, config: &LocalizerConfig) -> PairScores {
    let (mut src, mut dst, mut same_label) = (Vec::new(), Vec::new(), 0);
    let mut per_extractor = Vec::with_capacity(query.len());
    for ((&(qf, ql), &(df, dl)), o) in query.iter().zip(database).zip(options) {
        let m = match_feature_sets(qf, df, o);
        for mm in &m {
            let (q, d) = (qf.keypoints[mm.query as usize], df.keypoints[mm.train as usize]);
            src.push((q.x as f64, q.y as f64));
            dst.push((d.x as f64, d.y as f64));
            let (lq, ld) = (ql[mm.query as usize], dl[mm.train as usize]);
            same_label += (lq != UNLABELED && lq == ld) as usize;
        }
        per_extractor.push(m);
    }
    let opts = RansacOptions { max_error_px: homography_threshold_px, seed: config.seed, max_iterations: HOMOGRAPHY_MAX_ITERATIONS, ..Default::default() };
    let s_c = estimate_homography(&src, &dst, &opts).map(|r| r.num_inliers).unwrap_or(0);
    let s_r = semantic_consistency_weight(s_c, same_label, config.scw_alpha1, config.scw_alpha2);
    PairScores { per_extractor, matches: src.len(), s_c, s_f: same_label, s_r }
}

/// Matches the query to each retrieved image with the first `extractors` of the query's
/// extractors (each against the map's extractor of `models.map_extractors`), and scores
/// each candidate by SCW (Eq. 1). An error is a map row that could not be read.
pub fn match_candidates(map: &MapIndex, models: &QueryModels, outputs: &NetworkOutputs, retrieved: &[(usize, f32)], extractors: usize, config: &LocalizerConfig) -> Result<Vec<CandidateMatches>> {
    let query: Vec<(&FeatureSet, &[u8])> = outputs.features.iter().zip(&outputs.labels).take(extractors).map(|(f, l)| (f, l.as_slice())).collect();
    let options = models.match_options();
    retrieved
        .iter()
        .map(|&(image, global_score)| {
            let data = map.features.image(image)?;
            let database: Vec<(&FeatureSet, &[u8])> = models.map_extractors.iter().take(extractors).map(|&x| (&data.features[x].features, data.features[x].labels.as_slice())).collect();
            // The transfer error is in the database image's pixels; the threshold is given
            // at the resolution its features were found at.
            let db_camera = &map.catalog.cameras[&map.catalog.images[image].camera_id];
            let scale = crate::image::resize_factor(db_camera.width, db_camera.height, map.catalog.config.max_image_size);
            let scores = score_pair(&query, &database, &options, config.homography_threshold_px * scale, config);
            Ok(CandidateMatches { image, data: data.clone(), global_score, per_extractor: scores.per_extractor, matches: scores.matches, s_c: scores.s_c, s_f: scores.s_f, s_r: scores.s_r })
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::features::Keypoint;
    use rand::{Rng, SeedableRng};

    /// A database image and a query related by a known homography: 60 keypoints seen in
    /// both (the same descriptor, the query's at the homography's image of the
    /// database's), 40 query keypoints matched to the wrong place, labels that agree on
    /// 25 of the right and 10 of the wrong matches.
    #[test]
    fn s_c_counts_the_homography_inliers_and_s_f_the_matches_with_one_label() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(12);
        let h = crate::geometry::similarity_about(320.0, 240.0, 10.0, 0.9);
        let dim = 16;
        let (mut query, mut database) = (FeatureSet::new("x", dim), FeatureSet::new("x", dim));
        let (mut query_labels, mut database_labels) = (Vec::new(), Vec::new());
        let at = |x: f64, y: f64| Keypoint { x: x as f32, y: y as f32, scale: 1.0, score: 1.0, reliability: 1.0, repeatability: 1.0 };
        for k in 0..100 {
            let d = (rng.random_range(20.0..620.0), rng.random_range(20.0..460.0));
            let right = k < 60;
            let q = if right { crate::geometry::apply_homography(&h, d.0, d.1).unwrap() } else { (rng.random_range(20.0..620.0), rng.random_range(20.0..460.0)) };
            let descriptor: Vec<f32> = (0..dim).map(|_| rng.random_range(-1.0..1.0)).collect();
            database.keypoints.push(at(d.0, d.1));
            database.descriptors.extend(&descriptor);
            query.keypoints.push(at(q.0, q.1));
            query.descriptors.extend(&descriptor);
            database_labels.push(1u8);
            query_labels.push(if (right && k < 25) || (!right && k < 70) { 1 } else { 2 });
        }
        crate::features::l2_normalize_rows(&mut query.descriptors, dim);
        crate::features::l2_normalize_rows(&mut database.descriptors, dim);
        let config = LocalizerConfig::default();
        let scores = score_pair(&[(&query, &query_labels)], &[(&database, &database_labels)], &[MatchOptions::default()], 3.0, &config);
        assert_eq!(scores.matches, 100, "every keypoint finds its twin");
        assert_eq!(scores.s_c, 60);
        assert_eq!(scores.s_f, 35);
        assert_eq!(scores.s_r, semantic_consistency_weight(60, 35, config.scw_alpha1, config.scw_alpha2));
    }
}
