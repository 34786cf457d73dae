//! The query pipeline of the paper (modules ii and iii), as a sequence of stages, each in
//! its own module with a typed result that the report is filled from:
//!
//! 1. networks ([`networks`]): local features, keypoint labels, depth, global descriptor;
//! 2. retrieval, candidate matching and SCW re-ranking with a homography check ([`candidates`]);
//! 3. 2D-3D correspondences and the semantic consistency check ([`correspondences`]);
//! 4. pose clustering against wrong retrievals ([`verification`]);
//! 5. pooling of the candidates that agree ([`correspondences::pool_correspondences`]);
//! 6. weighted RANSAC PnP (Eq. 6) and the focal search ([`pose::estimate_pose`]);
//! 7. final checks: depth consistency verification (DCV) and the inlier count ([`pose::final_checks`]).
//!
//! The formulas themselves (Eqs. 1 and 4, SCC, the clustering) are pure functions in
//! [`stages`]. Every stage can be switched off for ablations ([`Stage`]); the thresholds
//! are in [`LocalizerConfig`]; the report ([`QueryReport`]) says what each stage did.

pub mod candidates;
pub mod config;
pub mod correspondences;
pub mod networks;
pub mod pose;
pub mod report;
pub mod stages;
pub mod verification;

use std::collections::BTreeSet;
use std::time::Instant;

use crate::bundle::MapBundle;
use crate::camera::Camera;
use crate::estimators::RansacOptions;
use crate::geometry::Pose;
use crate::retrieval::VladCodebook;
use crate::Result;

pub use config::{LocalizerConfig, Stage};
pub use correspondences::Correspondence;
pub use networks::{QueryImage, QueryModels};
pub use report::{CandidateReport, MatchCounts, QueryDetails, QueryReport};

/// The map, with what the pipeline derives from it once.
pub struct MapIndex {
    pub bundle: MapBundle,
    pub(crate) codebook: Option<VladCodebook>,
    pub(crate) global_matrix: Vec<f32>,
    /// Median camera-to-point distance: the unit of pose clustering distances.
    pub scene_scale: f64,
}

impl MapIndex {
    pub fn new(bundle: MapBundle) -> Self {
        let codebook = bundle.codebook.as_ref().map(|c| VladCodebook { dim: c.dim, centroids: c.centroids.clone() });
        let dim = bundle.global_descriptor_dim;
        let global_matrix: Vec<f32> =
            bundle.global_descriptors.iter().flat_map(|g| if g.len() == dim { g.clone() } else { vec![0.0; dim] }).collect();
        let scene_scale = bundle.scene_scale();
        MapIndex { bundle, codebook, global_matrix, scene_scale }
    }
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// Localizes one query image. Never makes a pose up: failures come back with a reason.
/// An error is a failure of the machinery (a network, the cache), not of the query.
pub fn localize(
    map: &MapIndex,
    models: &QueryModels,
    config: &LocalizerConfig,
    disabled: &BTreeSet<Stage>,
    query: &QueryImage,
    camera: &Camera,
    focal_known: bool,
) -> Result<(QueryReport, Option<Pose>, QueryDetails)> {
    let on = |s: Stage| !disabled.contains(&s);
    let mut report = QueryReport { name: query.name.to_string(), focal_px: camera.mean_focal(), ..Default::default() };
    let outputs = networks::run_networks(models, query, on(Stage::Dcv), &mut report)?;

    let t = Instant::now();
    let retrieved = candidates::retrieve(map, &outputs, config.top_k)?;
    report.timings_ms.insert("retrieval".into(), outputs.global_ms + ms(t));

    let t = Instant::now();
    let extractors = if on(Stage::Multi) { outputs.features.len() } else { 1 };
    let matched = candidates::match_candidates(map, &outputs, &retrieved, extractors, config);
    let kept = candidates::rank_candidates(&matched, on(Stage::Scw), config);
    let weights: Vec<f64> = matched.iter().map(|c| c.s_r).collect();
    let best_weight = kept.iter().map(|&i| weights[i]).fold(0.0, f64::max).max(1e-9);
    report.candidates = matched
        .iter()
        .enumerate()
        .map(|(i, c)| {
            let kept = kept.contains(&i);
            let rejected_by = (!kept).then(|| "scw".to_string());
            let image = map.bundle.images[c.image].name.clone();
            CandidateReport { image, global_score: c.global_score, matches: c.matches, s_c: c.s_c, s_f: c.s_f, s_r: c.s_r, kept, rejected_by, ..Default::default() }
        })
        .collect();
    report.timings_ms.insert("matching_scw".into(), ms(t));

    let t = Instant::now();
    let found = correspondences::correspondences(&map.bundle, &outputs, &matched, &kept, on(Stage::Scc));
    for &c in &kept {
        report.candidates[c].matches_2d3d = found.per_candidate[c].len();
    }
    let counts = &mut report.counts;
    (counts.per_extractor, counts.before_scc, counts.scc_dynamic, counts.scc_label_mismatch) = (found.per_extractor.clone(), found.before_scc, found.scc_dynamic, found.scc_label_mismatch);
    counts.after_scc = found.per_candidate.iter().map(Vec::len).sum();
    report.timings_ms.insert("matching_2d3d_scc".into(), ms(t));
    let mut details = QueryDetails { best_candidate: kept.first().map(|&c| matched[c].image), best_matches: found.best_matches, ..Default::default() };

    let t = Instant::now();
    let ransac = RansacOptions {
        max_error_px: config.pnp_threshold_px,
        seed: config.seed,
        max_iterations: config.ransac_max_iterations,
        weighted_sampling: config.weighted_sampling,
        ..Default::default()
    };
    let clustering = verification::cluster_candidates(camera, &found.per_candidate, &kept, on(Stage::Cluster), &ransac, map.scene_scale, config);
    for (&c, why) in clustering.without_matches.iter().map(|c| (c, "no 3D matches")).chain(clustering.outside_cluster.iter().map(|c| (c, "cluster"))) {
        report.candidates[c].rejected_by = Some(why.into());
    }
    for &(c, n) in &clustering.pose_inliers {
        report.candidates[c].pose_inliers = Some(n);
    }
    report.timings_ms.insert("cluster".into(), ms(t));

    let t = Instant::now();
    let pool = correspondences::pool_correspondences(&found.per_candidate, &clustering.used);
    report.counts.pooled = pool.len();
    details.features = outputs.features;
    if pool.len() < config.min_inliers.max(4) {
        report.failure = Some(format!("only {} 2D-3D matches after the filters (need {})", pool.len(), config.min_inliers.max(4)));
        return Ok((report, None, details));
    }
    let mu = on(Stage::Wransac).then(|| pose::reduction_ratios(&pool, &weights, best_weight));
    let Some(estimate) = pose::estimate_pose(camera, &pool, mu, focal_known, &ransac, config) else {
        report.failure = Some("RANSAC found no pose".into());
        return Ok((report, None, details));
    };
    let camera = estimate.estimated_camera.as_ref().unwrap_or(camera);
    report.focal_px = camera.mean_focal();
    if estimate.estimated_camera.is_some() {
        // "refined": a known focal moved within focal_tolerance; "estimated": searched from a guess.
        report.focal_source = if focal_known { "refined" } else { "estimated" }.into();
    }
    report.timings_ms.insert("ransac".into(), ms(t));
    report.counts.ransac_inliers = estimate.result.inliers.iter().filter(|&&inlier| inlier).count();

    let t = Instant::now();
    let checked = pose::final_checks(camera, &pool, &estimate.result, outputs.depth.as_ref(), config);
    if let Some(dcv) = &checked.depth_check {
        (report.counts.dcv_removed, report.counts.dcv_kept_removal) = (dcv.removed, dcv.accepted);
        details.dcv = dcv.costs.iter().map(|&(i, c, ok)| (pool[i], c, ok)).collect();
    }
    report.timings_ms.insert("dcv".into(), ms(t));
    details.depth = outputs.depth;
    report.counts.final_inliers = checked.inliers.len();
    report.mean_reprojection_error_px = Some(checked.mean_reprojection_error);
    if checked.inliers.len() < config.min_inliers {
        report.failure = Some(format!("only {} inliers (need {})", checked.inliers.len(), config.min_inliers));
        return Ok((report, None, details));
    }
    let (q, tr) = (checked.pose.qvec(), checked.pose.tvec());
    report.pose = Some([q[0], q[1], q[2], q[3], tr[0], tr[1], tr[2]]);
    report.localized = true;
    Ok((report, Some(checked.pose), details))
}
