//! The query pipeline of the paper (modules ii and iii), as a sequence of stages, each in
//! its own module with a typed result that the report is filled from:
//!
//! 1. networks ([`networks`]): local features, keypoint labels, depth, global descriptor;
//! 2. retrieval, candidate matching and SCW re-ranking with a homography check ([`candidates`]);
//! 3. per kept candidate, its 2D-3D correspondences and the semantic consistency check
//!    ([`correspondences`]);
//! 4. per candidate, a pose from its own correspondences, and pose clustering against
//!    wrong retrievals ([`verification`]);
//! 5. per candidate that goes on, depth consistency verification (DCV) with its own pose
//!    ([`depth_check`]);
//! 6. pooling of what those candidates kept ([`correspondences::pool_correspondences`]);
//! 7. weighted RANSAC PnP (Eq. 6, mu from SCW normalised over the pooled candidates) and
//!    the focal search ([`pose::estimate_pose`]), then the final pose ([`pose::final_pose`]),
//!    refined once more against the map keypoints' rays ([`pose::keypoint_ray_pose`]) or,
//!    when asked, on the descriptor maps ([`pose::featuremetric_pose`]).
//!
//! This is the paper's order (Sec. 2.5): "after incorrect matches are removed by SCC and
//! DCV in per query-retrieval pair, an overall set of matches are taken ... allowing the
//! final PnP pose computation".
//!
//! The formulas themselves (Eqs. 1 and 4, the clustering) are pure functions in
//! [`stages`]; SCC's and DCV's rules, plain or calibrated by the map's measurement of its
//! networks, in [`rules`]. Every stage can be switched off for ablations ([`Stage`]); the thresholds
//! are in [`LocalizerConfig`]; the report ([`QueryReport`]) says what each stage did.

pub mod candidates;
pub mod config;
pub mod correspondences;
pub mod depth_check;
pub mod intrinsics;
pub mod localizer;
pub mod networks;
pub mod pose;
pub mod prior;
pub mod report;
pub mod rules;
pub mod stages;
pub mod verification;

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::time::Instant;

use crate::bundle::{FeatureStore, MapCatalog, OpenedMap, Retrieval};
use crate::camera::Camera;
use crate::features::featuremetric;
use crate::geometry::Pose;
use crate::retrieval::{PositionPrior, VladCodebook};
use crate::Result;

pub use config::{LocalizerConfig, Stage};
pub use correspondences::Correspondence;
pub use intrinsics::query_camera;
pub use localizer::{BadInput, Localized, Localizer, QueryOutputs, SccMatches};
pub use networks::{QueryImage, QueryModels};
pub use prior::{PriorSource, QueryPrior};
pub use report::{CandidateReport, MatchCounts, QueryDetails, QueryReport};

/// The map opened for queries, with what the pipeline derives from it once.
pub struct MapIndex {
    /// What every query needs. Its global descriptors are moved into the retrieval
    /// matrix (one copy of them in memory), so `catalog.global_descriptors` is empty.
    pub catalog: MapCatalog,
    /// The retrieved images' features and points, read on demand.
    pub features: FeatureStore,
    pub(crate) codebook: Option<VladCodebook>,
    /// The global descriptors, one row per image (zeros for an image without one).
    pub(crate) global_matrix: Vec<f32>,
    /// Each image's camera centre in the map's frame (none for an unregistered image).
    camera_centres: Vec<Option<[f64; 3]>>,
    /// Median camera-to-point distance: the unit of pose clustering distances.
    pub scene_scale: f64,
    /// The row count of every table of the bundle.
    pub table_rows: BTreeMap<String, usize>,
}

impl MapIndex {
    /// Opens the bundle at `path` for queries ([`MapCatalog::open_with`]), retrieving as
    /// `retrieval` says.
    pub fn open(path: &Path, retrieval: Retrieval) -> Result<Self> {
        let OpenedMap { mut catalog, features, scene_scale, table_rows } = MapCatalog::open_with(path, retrieval)?;
        let codebook = catalog.codebook.as_ref().map(|c| VladCodebook { dim: c.dim, centroids: c.centroids.clone() });
        let dim = catalog.global_descriptor_dim;
        let mut global_matrix = Vec::with_capacity(dim * catalog.images.len());
        for g in std::mem::take(&mut catalog.global_descriptors) {
            if g.len() == dim {
                global_matrix.extend_from_slice(&g);
            } else {
                global_matrix.extend(std::iter::repeat_n(0.0, dim));
            }
        }
        let camera_centres = catalog.images.iter().map(|im| im.pose.as_ref().map(|p| p.center().into())).collect();
        Ok(MapIndex { catalog, features, codebook, global_matrix, camera_centres, scene_scale, table_rows })
    }

    /// The images whose camera centre lies within `prior`, in index order.
    pub fn images_within(&self, prior: &PositionPrior) -> Vec<usize> {
        self.camera_centres.iter().enumerate().filter(|(_, c)| c.is_some_and(|c| prior.contains(c))).map(|(i, _)| i).collect()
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
    camera_known: bool,
) -> Result<(QueryReport, Option<Pose>, QueryDetails)> {
    let on = |s: Stage| !disabled.contains(&s);
    let mut report = QueryReport { name: query.name.to_string(), focal_px: camera.mean_focal(), ..Default::default() };
    let outputs = networks::run_networks(models, query, on(Stage::Dcv), &mut report)?;

    let t = Instant::now();
    let within = query.prior.map(|prior| map.images_within(&prior.region));
    if let (Some(prior), Some(images)) = (query.prior, &within) {
        let region = &prior.region;
        report.prior = Some(report::PriorReport { near: region.to_string(), horizontal: region.horizontal, images_within: images.len(), source: prior.source.clone() });
        if images.is_empty() {
            let from = match &prior.source {
                PriorSource::Given => "X,Y[,Z],R in the map's frame): widen its radius or check its frame".to_string(),
                PriorSource::ExifGps(fix) | PriorSource::Geolocation(fix) => format!("from the {} fix {} in the map's east-north-up frame): the map does not cover where the photo says it was taken", prior.source.name(), fix.position),
            };
            report.failure = Some(format!("no map image has its camera within the position prior {region} ({from}"));
            return Ok((report, None, QueryDetails::default()));
        }
    }
    let retrieved = candidates::retrieve(map, &outputs, config.top_k, config.retrieval_shortlist, within.as_deref())?;
    report.timings_ms.insert("retrieval".into(), outputs.global_ms + ms(t));

    let t = Instant::now();
    let extractors = if on(Stage::Multi) { outputs.features.len() } else { 1 };
    let matched = candidates::match_candidates(map, models, &outputs, &retrieved, extractors, config)?;
    let kept = candidates::rank_candidates(&matched, on(Stage::Scw), config);
    let weights: Vec<f64> = matched.iter().map(|c| c.s_r).collect();
    report.candidates = report::candidate_reports(&map.catalog, &matched, &kept);
    report.timings_ms.insert("matching_scw".into(), ms(t));

    let t = Instant::now();
    let semantic_rules = rules::SemanticRules::for_map(&map.catalog.labels, &map.catalog.network_calibration, config.semantic_rules, config);
    let depth_rules = rules::DepthRules::for_map(&map.catalog.network_calibration, config.depth_rules, config);
    let found = correspondences::correspondences(&map.catalog.labels, &models.map_extractors, &outputs, &matched, &kept, on(Stage::Scc).then_some(&semantic_rules));
    for &c in &kept {
        report.candidates[c].matches_2d3d = found.per_candidate[c].len();
    }
    report.counts.record_scc(&found);
    report.timings_ms.insert("matching_2d3d_scc".into(), ms(t));
    let mut details = QueryDetails { best_candidate: kept.first().map(|&c| matched[c].image), best_matches: found.best_matches, map_extractors: models.map_extractors.clone(), ..Default::default() };

    let t = Instant::now();
    // Pixel thresholds are given at the resolution the query's features were found at.
    let ransac = config.pnp_ransac(crate::image::resize_factor(camera.width, camera.height, map.catalog.config.max_image_size));
    let (with_matches, without_matches): (Vec<usize>, Vec<usize>) = kept.iter().partition(|&&c| !found.per_candidate[c].is_empty());
    let with_dcv = on(Stage::Dcv) && outputs.depth.is_some() && depth_rules.active;
    let need_poses = on(Stage::Cluster) || with_dcv;
    let poses = if need_poses { verification::candidate_poses(camera, &found.per_candidate, &with_matches, &ransac) } else { vec![None; matched.len()] };
    let clustering = verification::cluster_candidates(&with_matches, &poses, on(Stage::Cluster), map.scene_scale, config);
    for (&c, why) in without_matches.iter().map(|c| (c, "no 3D matches")).chain(clustering.outside_cluster.iter().map(|c| (c, "cluster"))) {
        report.candidates[c].rejected_by = Some(why.into());
    }
    for (c, pose) in poses.iter().enumerate() {
        report.candidates[c].pose_inliers = pose.as_ref().map(|p| p.num_inliers);
    }
    report.timings_ms.insert("cluster".into(), ms(t));

    let t = Instant::now();
    let mut per_candidate = found.per_candidate;
    if let (Some(depth), true) = (&outputs.depth, with_dcv) {
        // DCV judges each match by the candidate's pose: its estimated depths (Eq. 3) and
        // the safeguard's reprojection. A guessed focal (no intrinsics, no EXIF) makes
        // both wrong away from the image centre, so the camera is first estimated on the
        // pooled matches and the candidates' poses are found again with it.
        let estimated = if camera_known { None } else { depth_check::camera_for_dcv(camera, &per_candidate, &clustering.used, &ransac, config) };
        let (dcv_camera, dcv_poses) = match &estimated {
            Some(c) => (c, verification::candidate_poses(c, &per_candidate, &clustering.used, &ransac)),
            None => (camera, poses.clone()),
        };
        for (c, check, checked) in depth_check::verify_candidates(dcv_camera, &mut per_candidate, &clustering.used, &dcv_poses, depth, depth_rules.threshold, &ransac, config) {
            (report.candidates[c].dcv_flagged, report.candidates[c].dcv_removed) = (check.flagged.len(), check.removed());
            (report.counts.dcv_flagged, report.counts.dcv_removed) = (report.counts.dcv_flagged + check.flagged.len(), report.counts.dcv_removed + check.removed());
            details.dcv.extend(checked.into_iter().zip(&check.costs).zip(&check.kept).map(|((m, &cost), &kept)| (m, cost, kept)));
        }
    }
    report.timings_ms.insert("dcv".into(), ms(t));
    report.rules = report::RulesReport { scc: on(Stage::Scc).then_some(semantic_rules.report), dcv: on(Stage::Dcv).then_some(depth_rules) };

    let t = Instant::now();
    let pool = correspondences::pool_correspondences(&per_candidate, &clustering.used);
    report.counts.pooled = pool.len();
    details.features = outputs.features;
    details.depth = outputs.depth;
    if pool.len() < config.min_inliers.max(4) {
        report.failure = Some(format!("only {} 2D-3D matches after the filters (need {})", pool.len(), config.min_inliers.max(4)));
        return Ok((report, None, details));
    }
    // mu (Eq. 6): S_R normalised over the candidates that reach the pooled RANSAC; without
    // SCW there is no S_R, and every mu is 1.
    let mu = match (on(Stage::Wransac), on(Stage::Scw)) {
        (false, _) => None,
        (true, true) => Some(pose::reduction_ratios(&pool, &weights, &clustering.used)),
        (true, false) => Some(vec![1.0; pool.len()]),
    };
    let Some(estimate) = pose::estimate_pose(camera, &pool, mu, camera_known, &ransac, config) else {
        report.failure = Some("RANSAC found no pose".into());
        return Ok((report, None, details));
    };
    let camera = estimate.estimated_camera.as_ref().unwrap_or(camera);
    report.focal_px = camera.mean_focal();
    if estimate.estimated_camera.is_some() {
        // "refined": a known focal moved within focal_tolerance; "estimated": searched from a guess.
        report.focal_source = if camera_known { "refined" } else { "estimated" }.into();
    }
    report.camera = crate::camera::format_intrinsics_line(query.name, camera);
    report.timings_ms.insert("ransac".into(), ms(t));
    report.counts.ransac_inliers = estimate.result.inliers.iter().filter(|&&inlier| inlier).count();

    let mut checked = pose::final_pose(camera, &pool, &estimate.result, &ransac);
    // The map keypoint each inlier was matched to, and its image's camera and pose.
    let map_keypoint = |m: &Correspondence| {
        let candidate = &matched[m.candidate];
        let set = &candidate.data.features.get(models.map_extractors[m.extractor])?.features;
        let image = &map.catalog.images[candidate.image];
        Some((set, set.keypoints.get(m.map_keypoint)?, map.catalog.cameras.get(&image.camera_id)?, image.pose.as_ref()?))
    };
    let t = Instant::now();
    if config.featuremetric_refinement {
        let reference = |m: &Correspondence| {
            let (set, keypoint, map_camera, map_pose) = map_keypoint(m)?;
            let offset = featuremetric::reference_offset_in_view(map_camera, map_pose, keypoint, &m.point, camera, &checked.pose)?;
            Some(pose::FeatureReference { descriptor: set.descriptor(m.map_keypoint), sampled_offset_px: offset })
        };
        let (refined, moves) = pose::featuremetric_pose(camera, &pool, &checked, &details.features, reference, &ransac);
        (checked, report.counts.featuremetric_moved, report.counts.featuremetric_median_shift_px) = (refined, moves.moved, moves.median_shift_px);
        report.timings_ms.insert("featuremetric".into(), ms(t));
    } else if config.keypoint_ray_refinement != Some(false) {
        // Unset: the matches of extractors that place keypoints between pixels, on a map
        // whose keypoints were (an integer keypoint's residual is where its pixel grid
        // fell, which does not repeat in another view).
        let moves_extractor: Vec<bool> = models.extractors.iter().map(|e| config.keypoint_ray_refinement == Some(true) || (map.catalog.config.subpixel && e.detects_at_full_resolution())).collect();
        let map_residual = |m: &Correspondence| {
            if !moves_extractor[m.extractor] {
                return None;
            }
            let (_, keypoint, map_camera, map_pose) = map_keypoint(m)?;
            featuremetric::pixel_offset_in_view(map_camera, map_pose, (keypoint.x as f64, keypoint.y as f64), &m.point, camera, &checked.pose)
        };
        let (refined, moves) = pose::keypoint_ray_pose(camera, &pool, &checked, map_residual, &ransac);
        (checked, report.counts.keypoint_ray_moved, report.counts.keypoint_ray_median_shift_px) = (refined, moves.moved, moves.median_shift_px);
        report.timings_ms.insert("keypoint_rays".into(), ms(t));
    }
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
