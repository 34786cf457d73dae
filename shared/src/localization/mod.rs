//! The query pipeline of the paper (modules ii and iii): retrieval, SCW re-ranking with a
//! homography check, SCC, multiple extractors, pose clustering, weighted-RANSAC PnP and
//! DCV. Every stage can be switched off for ablations ([`Stage`]); the report says what
//! each stage did.

pub mod stages;

use std::collections::BTreeSet;
use std::time::Instant;

use ::image::RgbImage;
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::bundle::MapBundle;
use crate::camera::Camera;
use crate::depth::{DepthMap, DepthPredictor};
use crate::estimators::{estimate_absolute_pose, estimate_homography, mean_reprojection_error, refine_pose, RansacOptions, RansacReport, Scoring};
use crate::features::cache::{labels_fingerprint, FeatureCache};
use crate::features::{FeatureSet, LocalFeatureExtractor};
use crate::geometry::Pose;
use crate::matching::{match_feature_sets, MatchOptions};
use crate::retrieval::{top_k_cosine, GlobalDescriptorModel, VladCodebook};
use crate::semantics::{Segmenter, UNLABELED};
use crate::{Error, Result};
use stages::{adaptive_ordinal_cost, largest_pose_cluster, select_candidates, semantic_consistency_check, semantic_consistency_weight, SccVerdict};

/// Stages that `--disable` can switch off.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Stage {
    Scw,
    Scc,
    Multi,
    Cluster,
    Wransac,
    Dcv,
}

impl Stage {
    pub const ALL: [Stage; 6] = [Stage::Scw, Stage::Scc, Stage::Multi, Stage::Cluster, Stage::Wransac, Stage::Dcv];

    pub fn name(self) -> &'static str {
        match self {
            Stage::Scw => "scw",
            Stage::Scc => "scc",
            Stage::Multi => "multi",
            Stage::Cluster => "cluster",
            Stage::Wransac => "wransac",
            Stage::Dcv => "dcv",
        }
    }

    pub fn parse_list(text: &str) -> Result<BTreeSet<Stage>> {
        text.split(',')
            .map(str::trim)
            .filter(|s| !s.is_empty())
            .map(|s| {
                Stage::ALL.into_iter().find(|st| st.name() == s).ok_or_else(|| {
                    Error::Invalid(format!("unknown stage '{s}' in --disable; stages: scw, scc, multi, cluster, wransac, dcv"))
                })
            })
            .collect()
    }
}

/// Thresholds of the pipeline (defaults tuned on the shared data and the synthetic scene).
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LocalizerConfig {
    /// Database images retrieved by global descriptor.
    pub top_k: usize,
    /// Eq. 1 weights of homography inliers (S_c) and same-label matches (S_f).
    pub scw_alpha1: f64,
    pub scw_alpha2: f64,
    /// Candidates kept after SCW: at most this many ...
    pub scw_keep: usize,
    /// ... with S_R at least this fraction of the best.
    pub scw_min_ratio: f64,
    /// Homography RANSAC threshold, pixels.
    pub homography_threshold_px: f64,
    /// PnP RANSAC threshold e_t, pixels (scaled by mu in weighted RANSAC, Eq. 6).
    pub pnp_threshold_px: f64,
    /// Pose clustering: centres within this fraction of the scene scale ...
    pub cluster_distance_fraction: f64,
    /// ... and orientations within this angle belong together.
    pub cluster_angle_deg: f64,
    /// A candidate's own pose needs this many inliers to take part in clustering.
    pub cluster_min_inliers: usize,
    /// DCV: matches whose normalised adaptive ordinal cost exceeds this are removed.
    pub dcv_threshold: f64,
    /// A pose needs at least this many inliers.
    pub min_inliers: usize,
    pub ransac_max_iterations: usize,
    pub seed: u64,
    /// For queries without known intrinsics (no file line, no EXIF): search the focal
    /// length that minimises the inliers' reprojection error, from half to twice the guess,
    /// then twice more within 15 % of the estimate.
    pub estimate_unknown_focal: bool,
    /// Intrinsics from a file: refine the focal length within this relative tolerance
    /// (0: keep it fixed). A focal calibrated by another reconstruction is only
    /// consistent with the map to a few percent; on the sacre_coeur leave-one-out the
    /// fixed focal put the telephoto views 2-4% of the scene scale off along their
    /// axes (6/10 localized), refined within 5% they all are (10/10). With an exactly
    /// calibrated camera it costs a little: median 0.016 -> 0.021 m on the synthetic scene.
    pub focal_tolerance: f64,
    /// Weighted RANSAC also biases its sampling by mu (off: 5/10 against 6/10 on the
    /// sacre_coeur leave-one-out).
    pub weighted_sampling: bool,
}

impl Default for LocalizerConfig {
    fn default() -> Self {
        LocalizerConfig {
            top_k: 10,
            scw_alpha1: 1.0,
            scw_alpha2: 1.0,
            scw_keep: 5,
            scw_min_ratio: 0.2,
            homography_threshold_px: 12.0,
            pnp_threshold_px: 8.0,
            cluster_distance_fraction: 0.1,
            cluster_angle_deg: 15.0,
            cluster_min_inliers: 12,
            dcv_threshold: 3.0,
            min_inliers: 12,
            ransac_max_iterations: 10_000,
            seed: 0,
            estimate_unknown_focal: true,
            focal_tolerance: 0.05,
            weighted_sampling: false,
        }
    }
}

/// The networks a query needs, loaded once, and an optional cache of their outputs.
pub struct QueryModels {
    pub extractors: Vec<Box<dyn LocalFeatureExtractor>>,
    pub segmenter: Option<Segmenter>,
    pub depth: Option<DepthPredictor>,
    pub global: Option<GlobalDescriptorModel>,
    /// Network outputs are looked up here first (by the query's content hash and each
    /// model's fingerprint) and stored after they are computed; their timings then say
    /// how long the lookup took.
    pub cache: Option<FeatureCache>,
}

/// One query image.
pub struct QueryImage<'a> {
    pub name: &'a str,
    pub image: &'a RgbImage,
    /// SHA-256 of the image file, the key of [`QueryModels::cache`] (no caching without it).
    pub sha256: Option<String>,
}

/// What the networks say about a query.
struct NetworkOutputs {
    features: Vec<FeatureSet>,
    /// Per extractor, the label of each keypoint.
    labels: Vec<Vec<u8>>,
    depth: Option<DepthMap>,
    global: Option<Vec<f32>>,
    /// Milliseconds the global descriptor took.
    global_ms: f64,
}

/// A network output from the cache when it has one (`get`), else computed and stored
/// there (`put`); `computed` is set when it had to be computed.
fn cached_or_computed<T>(
    cache: Option<(&FeatureCache, &str)>,
    computed: &mut bool,
    get: impl FnOnce(&FeatureCache, &str) -> Result<Option<T>>,
    compute: impl FnOnce() -> Result<T>,
    put: impl FnOnce(&FeatureCache, &str, &T) -> Result<()>,
) -> Result<T> {
    if let Some(v) = cache.map(|(c, sha)| get(c, sha)).transpose()?.flatten() {
        return Ok(v);
    }
    *computed = true;
    let v = compute()?;
    if let Some((c, sha)) = cache {
        put(c, sha, &v)?;
    }
    Ok(v)
}

/// Runs the query's networks (or finds their outputs in the cache), timing each.
fn run_networks(models: &QueryModels, query: &QueryImage, with_depth: bool, report: &mut QueryReport) -> Result<NetworkOutputs> {
    let image = query.image;
    let cache = models.cache.as_ref().zip(query.sha256.as_deref());
    let mut computed = false;
    let t = Instant::now();
    let mut features = Vec::new();
    for ex in &models.extractors {
        let t1 = Instant::now();
        let fp = ex.fingerprint();
        let set = cached_or_computed(cache, &mut computed, |c, sha| c.get_features(sha, &fp), || ex.extract(image), |c, sha, set| c.put_features(sha, &fp, set))?;
        features.push(set);
        report.timings_ms.insert(format!("net_{}", ex.name()), ms(t1));
    }
    let mut labels: Vec<Vec<u8>> = features.iter().map(|f| vec![UNLABELED; f.len()]).collect();
    if let Some(seg) = &models.segmenter {
        let t1 = Instant::now();
        let mut label_map = None;
        for ((ex, set), kp_labels) in models.extractors.iter().zip(&features).zip(&mut labels) {
            let key = labels_fingerprint(&ex.fingerprint(), seg.sha256());
            *kp_labels = cached_or_computed(
                cache,
                &mut computed,
                |c, sha| Ok(c.get_labels(sha, &key)?.filter(|l| l.len() == set.len())),
                || {
                    if label_map.is_none() {
                        label_map = Some(seg.segment(image)?);
                    }
                    let map = label_map.as_ref().expect("computed above");
                    Ok(set.keypoints.iter().map(|k| map.label_at(k.x, k.y)).collect())
                },
                |c, sha, l| c.put_labels(sha, &key, l),
            )?;
        }
        report.timings_ms.insert(format!("net_{}", seg.name()), ms(t1));
    }
    let depth = match &models.depth {
        Some(d) if with_depth => {
            let t1 = Instant::now();
            let fp = d.fingerprint();
            let map = cached_or_computed(
                cache,
                &mut computed,
                |c, sha| Ok(c.get_output(sha, &fp)?.and_then(|v| DepthMap::from_f32s(&v))),
                || d.predict(image),
                |c, sha, m| c.put_output(sha, &fp, &m.to_f32s()),
            )?;
            report.timings_ms.insert(format!("net_{}", d.name()), ms(t1));
            Some(map)
        }
        _ => None,
    };
    report.timings_ms.insert("networks".into(), ms(t));
    // The global descriptor counts as retrieval time.
    let mut global_ms = 0.0;
    let global = match &models.global {
        Some(g) => {
            let t1 = Instant::now();
            let fp = g.fingerprint();
            let v = cached_or_computed(
                cache,
                &mut computed,
                |c, sha| Ok(c.get_output(sha, &fp)?.filter(|v| v.len() == g.dim())),
                || g.describe(image),
                |c, sha, v| c.put_output(sha, &fp, v),
            )?;
            global_ms = ms(t1);
            report.timings_ms.insert(format!("net_{}", g.name()), global_ms);
            Some(v)
        }
        None => None,
    };
    report.networks_cached = cache.is_some() && !computed;
    Ok(NetworkOutputs { features, labels, depth, global, global_ms })
}

/// The map, with what the pipeline derives from it once.
pub struct MapIndex {
    pub bundle: MapBundle,
    codebook: Option<VladCodebook>,
    global_matrix: Vec<f32>,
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
    pub per_extractor: std::collections::BTreeMap<String, usize>,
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
    pub timings_ms: std::collections::BTreeMap<String, f64>,
    /// Every network output came from the cache (`--cache`): the network timings are
    /// lookups, not inference.
    pub networks_cached: bool,
}

/// One 2D-3D correspondence and where it came from.
#[derive(Clone, Copy, Debug)]
pub struct Correspondence {
    pub pixel: (f64, f64),
    pub point: Vector3<f64>,
    pub point_id: u32,
    pub extractor: usize,
    pub query_keypoint: usize,
    pub candidate: usize,
}

/// What the visualisations need besides the report.
pub struct QueryDetails {
    pub features: Vec<FeatureSet>,
    /// Best kept candidate's image index, and (query keypoint, db keypoint, extractor, SCC verdict).
    pub best_candidate: Option<usize>,
    pub best_matches: Vec<(usize, usize, usize, SccVerdict)>,
    /// Final inliers with DCV cost (normalised), when DCV ran.
    pub dcv: Vec<(Correspondence, f64, bool)>,
    pub depth: Option<crate::depth::DepthMap>,
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// The first search of an unknown focal, as factors of the guess (1.2 x the longest side).
const UNKNOWN_FOCAL_RANGE: (f64, f64) = (0.5, 2.0);
/// Searches of an unknown focal in all (the first included); the later ones look within
/// this factor either way of the estimate, from the pose and inliers that RANSAC found
/// with it. So the focal may end up at 2 x 1.15^2 = 2.6 x the guess: sacre_coeur's
/// telephoto views have about 2.2 x, and the first search stopped at its edge of 2 x.
/// It also corrects a first search made from a poor pose (the pose RANSAC found with the
/// guessed focal). On the sacre_coeur leave-one-out with the focal unknown, one search
/// localized 5/10, the misses' focals 8-12 % off the reference reconstruction's; with
/// the rounds every focal is within 3 % of it and all 10 are inside (2 % of the scene
/// scale, 2 deg).
const UNKNOWN_FOCAL_ROUNDS: usize = 3;
const UNKNOWN_FOCAL_REFINE: f64 = 1.15;
/// The search minimises the inliers' reprojection error; RANSAC with the focal found is a
/// guard against a search gone wrong, which loses many inliers. A focal that fits better
/// may trade a boundary inlier or two: on one sacre_coeur fold (known intrinsics) the
/// refined focal kept 947 of 948 inliers, and refusing it for that left the pose 2.4 % of
/// the scene scale off.
const FOCAL_SEARCH_MAX_INLIER_LOSS: f64 = 0.01;
/// A search that moves the focal by less than this (log factor, about 0.5 %) ends the rounds.
const UNKNOWN_FOCAL_SETTLED: f64 = 0.005;

/// The focal scale in [lo, hi] whose pose, refined on the inliers, reprojects them best:
/// 25 log-spaced factors, then 13 around the best at a sixth of the step.
fn search_focal_factor(camera: &Camera, pixels: &[(f64, f64)], points: &[Vector3<f64>], pose: &Pose, lo: f64, hi: f64) -> f64 {
    let fit = |factor: f64| {
        let cam = camera.with_focal_scale(factor);
        let p = refine_pose(&cam, pixels, points, pose, 30);
        mean_reprojection_error(&cam, pixels, points, &p)
    };
    let best = |factors: Vec<f64>| factors.into_iter().map(|f| (fit(f), f)).min_by(|a, b| a.0.total_cmp(&b.0)).map(|(_, f)| f).unwrap_or(1.0);
    let step = (hi / lo).ln() / 24.0;
    let coarse = best((0..=24).map(|k| lo * (step * k as f64).exp()).collect());
    best((-6..=6).map(|k| (coarse * (step / 6.0 * k as f64).exp()).clamp(lo, hi)).collect())
}

/// The focal search of [`localize`]: for each range in turn, the focal factor (of the
/// current camera) whose pose best reprojects the current inliers, then RANSAC again
/// with that camera, kept while it keeps its inliers (within
/// [`FOCAL_SEARCH_MAX_INLIER_LOSS`]). Stops when a search
/// moves the focal by less than [`UNKNOWN_FOCAL_SETTLED`]. Returns the camera found (none
/// if no search was kept) and the RANSAC result that goes with it.
#[allow(clippy::too_many_arguments)]
fn search_focal(
    camera: &Camera,
    pixels: &[(f64, f64)],
    points: &[Vector3<f64>],
    mut result: RansacReport<Pose>,
    ranges: &[(f64, f64)],
    opts: &RansacOptions,
    scoring: &Scoring,
    min_inliers: usize,
) -> (Option<Camera>, RansacReport<Pose>) {
    let mut estimated: Option<Camera> = None;
    for &(lo, hi) in ranges {
        if result.num_inliers < min_inliers {
            break;
        }
        let current = estimated.as_ref().unwrap_or(camera);
        let (ip, ipts): (Vec<(f64, f64)>, Vec<Vector3<f64>>) =
            result.inliers.iter().zip(pixels.iter().zip(points)).filter(|(&inlier, _)| inlier).map(|(_, (&px, &pt))| (px, pt)).unzip();
        let factor = search_focal_factor(current, &ip, &ipts, &result.model, lo, hi);
        let cam = current.with_focal_scale(factor);
        match estimate_absolute_pose(&cam, pixels, points, opts, scoring) {
            Some(r) if r.num_inliers as f64 >= (1.0 - FOCAL_SEARCH_MAX_INLIER_LOSS) * result.num_inliers as f64 => {
                result = r;
                estimated = Some(cam);
            }
            _ => break,
        }
        if factor.ln().abs() < UNKNOWN_FOCAL_SETTLED {
            break;
        }
    }
    (estimated, result)
}

/// Localizes one query image. Never makes a pose up: failures come back with a reason.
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
    let bundle = &map.bundle;

    // Networks.
    let NetworkOutputs { features, labels: query_labels, depth, global, global_ms } = run_networks(models, query, on(Stage::Dcv), &mut report)?;

    // Retrieval; the global network's time counts as part of it.
    let t = Instant::now();
    let query_global = match (global, &map.codebook) {
        (Some(v), _) => v,
        (None, Some(cb)) => cb.describe(&features[0].descriptors),
        (None, None) => return Err(Error::Invalid("the map has no global descriptors and no global model is configured".into())),
    };
    let retrieved = top_k_cosine(&query_global, &map.global_matrix, config.top_k);
    report.timings_ms.insert("retrieval".into(), global_ms + ms(t));

    // Per candidate: matches per extractor, homography check, SCW (Eq. 1).
    let t = Instant::now();
    let extractor_count = if on(Stage::Multi) { features.len() } else { 1 };
    let mut cand_matches: Vec<Vec<Vec<crate::matching::Match>>> = Vec::new();
    for &(img, score) in &retrieved {
        let db = &bundle.images[img];
        let mut per_extractor = Vec::new();
        let (mut src, mut dst) = (Vec::new(), Vec::new());
        let mut same_label = 0;
        for x in 0..extractor_count {
            let m = match_feature_sets(&features[x], &db.features[x].features, &MatchOptions::default());
            for mm in &m {
                let q = features[x].keypoints[mm.query as usize];
                let d = db.features[x].features.keypoints[mm.train as usize];
                src.push((q.x as f64, q.y as f64));
                dst.push((d.x as f64, d.y as f64));
                let (lq, ld) = (query_labels[x][mm.query as usize], db.features[x].labels[mm.train as usize]);
                same_label += (lq != UNLABELED && lq == ld) as usize;
            }
            per_extractor.push(m);
        }
        let opts = RansacOptions { max_error_px: config.homography_threshold_px, seed: config.seed, max_iterations: 2000, ..Default::default() };
        let s_c = estimate_homography(&src, &dst, &opts).map(|r| r.num_inliers).unwrap_or(0);
        let s_r = semantic_consistency_weight(s_c, same_label, config.scw_alpha1, config.scw_alpha2);
        report.candidates.push(CandidateReport { image: db.name.clone(), global_score: score, matches: src.len(), s_c, s_f: same_label, s_r, ..Default::default() });
        cand_matches.push(per_extractor);
    }
    let weights: Vec<f64> = report.candidates.iter().map(|c| c.s_r).collect();
    let kept: Vec<usize> = if on(Stage::Scw) {
        select_candidates(&weights, config.scw_keep, config.scw_min_ratio)
    } else {
        (0..report.candidates.len()).take(config.scw_keep).collect()
    };
    for (i, c) in report.candidates.iter_mut().enumerate() {
        c.kept = kept.contains(&i);
        if !c.kept {
            c.rejected_by = Some("scw".into());
        }
    }
    let best_weight = kept.iter().map(|&i| weights[i]).fold(0.0, f64::max).max(1e-9);
    report.timings_ms.insert("matching_scw".into(), ms(t));

    // 2D-3D matches of the kept candidates, SCC.
    let t = Instant::now();
    let mut details = QueryDetails { features: Vec::new(), best_candidate: kept.first().map(|&c| retrieved[c].0), best_matches: Vec::new(), dcv: Vec::new(), depth: None };
    let mut per_candidate: Vec<Vec<Correspondence>> = vec![Vec::new(); report.candidates.len()];
    for &c in &kept {
        let img = retrieved[c].0;
        let db = &bundle.images[img];
        for (x, ms_) in cand_matches[c].iter().enumerate() {
            for m in ms_ {
                let (qk, dk) = (m.query as usize, m.train as usize);
                let pid = db.features[x].point_ids[dk];
                let verdict = if pid >= 0 && on(Stage::Scc) {
                    semantic_consistency_check(query_labels[x][qk], bundle.points[pid as usize].label, &bundle.labels)
                } else {
                    SccVerdict::Keep
                };
                if Some(img) == details.best_candidate {
                    details.best_matches.push((qk, dk, x, verdict));
                }
                if pid < 0 {
                    continue;
                }
                *report.counts.per_extractor.entry(features[x].extractor.clone()).or_default() += 1;
                report.counts.before_scc += 1;
                match verdict {
                    SccVerdict::Dynamic => report.counts.scc_dynamic += 1,
                    SccVerdict::LabelMismatch => report.counts.scc_label_mismatch += 1,
                    SccVerdict::Keep => {
                        let k = features[x].keypoints[qk];
                        per_candidate[c].push(Correspondence {
                            pixel: (k.x as f64, k.y as f64),
                            point: bundle.points[pid as usize].xyz,
                            point_id: pid as u32,
                            extractor: x,
                            query_keypoint: qk,
                            candidate: c,
                        });
                    }
                }
            }
        }
        report.candidates[c].matches_2d3d = per_candidate[c].len();
    }
    report.counts.after_scc = per_candidate.iter().map(Vec::len).sum();
    report.timings_ms.insert("matching_2d3d_scc".into(), ms(t));

    // Pose clustering: one pose per candidate from its own matches.
    let t = Instant::now();
    let plain = RansacOptions {
        max_error_px: config.pnp_threshold_px,
        seed: config.seed,
        max_iterations: config.ransac_max_iterations,
        weighted_sampling: config.weighted_sampling,
        ..Default::default()
    };
    let mut used: Vec<usize> = kept.iter().copied().filter(|&c| !per_candidate[c].is_empty()).collect();
    for &c in &kept {
        if per_candidate[c].is_empty() {
            report.candidates[c].rejected_by = Some("no 3D matches".into());
        }
    }
    if on(Stage::Cluster) && used.len() > 1 {
        let poses: Vec<Option<Pose>> = used
            .iter()
            .map(|&c| {
                let (px, pts): (Vec<_>, Vec<_>) = per_candidate[c].iter().map(|m| (m.pixel, m.point)).unzip();
                let r = estimate_absolute_pose(camera, &px, &pts, &plain, &Scoring::Inliers)?;
                report.candidates[c].pose_inliers = Some(r.num_inliers);
                (r.num_inliers >= config.cluster_min_inliers).then_some(r.model)
            })
            .collect();
        let members = largest_pose_cluster(&poses, config.cluster_distance_fraction * map.scene_scale, config.cluster_angle_deg);
        if !members.is_empty() {
            let keep: Vec<usize> = members.iter().map(|&i| used[i]).collect();
            for &c in &used {
                if !keep.contains(&c) {
                    report.candidates[c].rejected_by = Some("cluster".into());
                }
            }
            used = keep;
        }
    }
    report.timings_ms.insert("cluster".into(), ms(t));

    // Pooled matches (one per query keypoint and 3D point), weighted RANSAC PnP (Eq. 6).
    let t = Instant::now();
    let mut seen = BTreeSet::new();
    let mut pool: Vec<Correspondence> = Vec::new();
    for &c in &used {
        for m in &per_candidate[c] {
            if seen.insert((m.extractor, m.query_keypoint, m.point_id)) {
                pool.push(*m);
            }
        }
    }
    report.counts.pooled = pool.len();
    if pool.len() < config.min_inliers.max(4) {
        report.failure = Some(format!("only {} 2D-3D matches after the filters (need {})", pool.len(), config.min_inliers.max(4)));
        details.features = features;
        return Ok((report, None, details));
    }
    let scoring = if on(Stage::Wransac) {
        // mu: the candidate's S_R normalised by the best kept one.
        Scoring::Weighted(pool.iter().map(|m| (weights[m.candidate] / best_weight).clamp(0.05, 1.0)).collect())
    } else {
        Scoring::Inliers
    };
    let (pixels, points): (Vec<(f64, f64)>, Vec<Vector3<f64>>) = pool.iter().map(|m| (m.pixel, m.point)).unzip();
    let Some(result) = estimate_absolute_pose(camera, &pixels, &points, &plain, &scoring) else {
        report.failure = Some("RANSAC found no pose".into());
        details.features = features;
        return Ok((report, None, details));
    };
    // Unknown intrinsics: a coarse-to-fine search of the focal length on the inliers, then
    // RANSAC again with the camera found; then narrower searches around the estimate,
    // each from the pose and inliers of the previous one (see UNKNOWN_FOCAL_ROUNDS).
    // Known intrinsics may be refined within a tolerance (focal_tolerance), in one round:
    // a focal from EXIF, or from another reconstruction, is only approximately
    // consistent with the map.
    let focal_ranges: Vec<(f64, f64)> = if !focal_known && config.estimate_unknown_focal {
        std::iter::once(UNKNOWN_FOCAL_RANGE).chain(std::iter::repeat_n((1.0 / UNKNOWN_FOCAL_REFINE, UNKNOWN_FOCAL_REFINE), UNKNOWN_FOCAL_ROUNDS - 1)).collect()
    } else if focal_known && config.focal_tolerance > 0.0 {
        vec![(1.0 / (1.0 + config.focal_tolerance), 1.0 + config.focal_tolerance)]
    } else {
        Vec::new()
    };
    let (estimated_camera, result) = search_focal(camera, &pixels, &points, result, &focal_ranges, &plain, &scoring, config.min_inliers);
    let camera = estimated_camera.as_ref().unwrap_or(camera);
    report.focal_px = camera.mean_focal();
    if estimated_camera.is_some() {
        // "refined": a known focal moved within focal_tolerance; "estimated": searched from a guess.
        report.focal_source = if focal_known { "refined" } else { "estimated" }.into();
    }
    report.timings_ms.insert("ransac".into(), ms(t));
    let mut inliers: Vec<usize> = (0..pool.len()).filter(|&i| result.inliers[i]).collect();
    report.counts.ransac_inliers = inliers.len();
    let subset = |idx: &[usize]| -> (Vec<(f64, f64)>, Vec<Vector3<f64>>) { idx.iter().map(|&i| (pixels[i], points[i])).unzip() };
    let mut pose = result.model;
    let (ip, ipts) = subset(&inliers);
    let mut error = mean_reprojection_error(camera, &ip, &ipts, &pose);

    // DCV: estimated depth (Eq. 3) against predicted depth, by the adaptive ordinal cost (Eq. 4).
    let t = Instant::now();
    if let (Some(d), true) = (&depth, inliers.len() > config.min_inliers) {
        let edv: Vec<f64> = inliers.iter().map(|&i| pose.transform(&points[i]).z).collect();
        let pdv: Vec<f64> = inliers.iter().map(|&i| d.depth_at(pixels[i].0 as f32, pixels[i].1 as f32) as f64).collect();
        let cost = adaptive_ordinal_cost(&edv, &pdv);
        let keep: Vec<usize> = inliers.iter().zip(&cost).filter(|(_, &c)| c <= config.dcv_threshold).map(|(&i, _)| i).collect();
        let removed = inliers.len() - keep.len();
        let mut accepted = false;
        if removed > 0 && keep.len() >= config.min_inliers {
            let (kp, kpts) = subset(&keep);
            let refined = refine_pose(camera, &kp, &kpts, &pose, 50);
            let new_error = mean_reprojection_error(camera, &kp, &kpts, &refined);
            // The paper's safeguard: keep the removal only if the remaining inliers fit better.
            if new_error < error {
                pose = refined;
                error = new_error;
                accepted = true;
            }
        }
        details.dcv = inliers.iter().zip(&cost).map(|(&i, &c)| (pool[i], c, c <= config.dcv_threshold)).collect();
        report.counts.dcv_removed = removed;
        report.counts.dcv_kept_removal = accepted;
        if accepted {
            inliers = keep;
        }
    }
    report.timings_ms.insert("dcv".into(), ms(t));
    details.depth = depth;
    details.features = features;
    report.counts.final_inliers = inliers.len();
    report.mean_reprojection_error_px = Some(error);
    if inliers.len() < config.min_inliers {
        report.failure = Some(format!("only {} inliers (need {})", inliers.len(), config.min_inliers));
        return Ok((report, None, details));
    }
    let (q, tr) = (pose.qvec(), pose.tvec());
    report.pose = Some([q[0], q[1], q[2], q[3], tr[0], tr[1], tr[2]]);
    report.localized = true;
    Ok((report, Some(pose), details))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimators::synthetic;
    use rand::SeedableRng;

    #[test]
    fn the_focal_search_recovers_a_focal_three_percent_off() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let truth = synthetic::cameras().remove(2).with_focal_scale(1.03);
        let scene = synthetic::scene(&mut rng, &truth, 300, 0.0, 0.3);
        // The pose the search starts from: the true one, seen through the wrong focal.
        let given = truth.with_focal_scale(1.0 / 1.03);
        let start = refine_pose(&given, &scene.pixels, &scene.points, &scene.pose, 30);
        let factor = search_focal_factor(&given, &scene.pixels, &scene.points, &start, 1.0 / 1.05, 1.05);
        assert!((factor - 1.03).abs() < 0.003, "factor {factor}");
        // Outside the tolerance the search stops at its edge instead of wandering off.
        let capped = search_focal_factor(&given, &scene.pixels, &scene.points, &start, 1.0 / 1.02, 1.02);
        assert!((capped - 1.02).abs() < 0.002, "capped factor {capped}");
    }

    /// A telephoto view (focal 2.25 x the default guess) of points 25 to 40 m away, as
    /// sacre_coeur's distant views: the rounds of search find the focal and the pose.
    #[test]
    fn an_unknown_telephoto_focal_is_found_by_the_rounds_of_search() {
        use rand::Rng;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(21);
        let guess = Camera::simple_radial(1000, 700, crate::camera::DEFAULT_FOCAL_FACTOR * 1000.0);
        let truth = guess.with_focal_scale(2.25);
        let pose = synthetic::random_pose(&mut rng);
        let noise = rand_distr::Normal::new(0.0, 0.7).unwrap();
        let (mut pixels, mut points) = (Vec::new(), Vec::new());
        for k in 0..400 {
            let px = (rng.random_range(0.0..999.0), rng.random_range(0.0..699.0));
            let n = truth.unproject(px.0, px.1);
            let xc = Vector3::new(n.x, n.y, 1.0) * rng.random_range(25.0..40.0);
            points.push(pose.inverse().transform(&xc));
            // A quarter outliers: random pixels.
            pixels.push(if k % 4 == 0 {
                (rng.random_range(0.0..999.0), rng.random_range(0.0..699.0))
            } else {
                use rand_distr::Distribution;
                (px.0 + noise.sample(&mut rng), px.1 + noise.sample(&mut rng))
            });
        }
        let opts = RansacOptions::default();
        let first = estimate_absolute_pose(&guess, &pixels, &points, &opts, &Scoring::Inliers).expect("a pose with the guessed focal");
        let ranges: Vec<(f64, f64)> =
            std::iter::once(UNKNOWN_FOCAL_RANGE).chain(std::iter::repeat_n((1.0 / UNKNOWN_FOCAL_REFINE, UNKNOWN_FOCAL_REFINE), UNKNOWN_FOCAL_ROUNDS - 1)).collect();
        let (camera, result) = search_focal(&guess, &pixels, &points, first, &ranges, &opts, &Scoring::Inliers, 12);
        let focal = camera.expect("the search keeps a camera").mean_focal();
        assert!((focal / truth.mean_focal() - 1.0).abs() < 0.02, "focal {focal} against {}", truth.mean_focal());
        let depth = 32.5;
        assert!(result.model.position_error(&pose) < 0.02 * depth, "position error {}", result.model.position_error(&pose));
        assert!(result.model.rotation_error_deg(&pose) < 0.5, "rotation error {}", result.model.rotation_error_deg(&pose));
    }
}
