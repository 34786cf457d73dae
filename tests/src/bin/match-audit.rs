//! `match-audit`: what SCC and DCV remove, judged by ground truth. For each query with a
//! known pose, the localizer's own stages run as in `localizer query` (networks,
//! retrieval and SCW, 2D-3D correspondences of the kept candidates, a pose per candidate,
//! clustering, DCV); every 2D-3D match is right when its 3D point reprojects within
//! `--threshold-px` (at the features' resolution) of its keypoint under the true pose.
//! Prints, per query and in all, how many right and wrong matches SCC removes (as
//! dynamic, as a label mismatch) and keeps, and how many DCV flags and removes.
//!
//! SCC and DCV follow the configuration's rules (`--set semantic_rules=plain` for the
//! paper's, `--set depth_rules=plain`).
//!
//!   match-audit --map MAP --images DIR --gt POSES --models DIR [--intrinsics FILE] [--cache FILE] [--threshold-px 4] [--set NAME=VALUE]...

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use shared::geometry::Pose;
use shared::localization::rules::{DepthRules, SccVerdict, SemanticRules};
use shared::localization::{candidates, correspondences, depth_check, networks, verification, Correspondence, LocalizerConfig, MapIndex, QueryImage, QueryModels, QueryReport};
use shared::model_runtime::{sha256_hex, ModelCatalog};
use shared::network_cache::NetworkOutputCache;

struct Args {
    map: PathBuf,
    images: PathBuf,
    gt: PathBuf,
    models: PathBuf,
    intrinsics: Option<PathBuf>,
    cache: Option<PathBuf>,
    threshold_px: f64,
    overrides: Vec<String>,
}

fn parse_args() -> Result<Args> {
    let mut it = std::env::args().skip(1);
    let (mut map, mut images, mut gt, mut models, mut intrinsics, mut cache, mut threshold_px) = (None, None, None, None, None, None, 4.0);
    let mut overrides = Vec::new();
    while let Some(flag) = it.next() {
        let mut value = || it.next().with_context(|| format!("{flag} needs a value"));
        match flag.as_str() {
            "--map" => map = Some(PathBuf::from(value()?)),
            "--images" => images = Some(PathBuf::from(value()?)),
            "--gt" => gt = Some(PathBuf::from(value()?)),
            "--models" => models = Some(PathBuf::from(value()?)),
            "--intrinsics" => intrinsics = Some(PathBuf::from(value()?)),
            "--cache" => cache = Some(PathBuf::from(value()?)),
            "--threshold-px" => threshold_px = value()?.parse().context("--threshold-px takes a number")?,
            "--set" => overrides.push(value()?),
            other => bail!("unknown argument {other}; usage: match-audit --map MAP --images DIR --gt POSES --models DIR [--intrinsics FILE] [--cache FILE] [--threshold-px 4] [--set NAME=VALUE]..."),
        }
    }
    let need = |v: Option<PathBuf>, name: &str| v.with_context(|| format!("{name} is required"));
    Ok(Args { map: need(map, "--map")?, images: need(images, "--images")?, gt: need(gt, "--gt")?, models: need(models, "--models")?, intrinsics, cache, threshold_px, overrides })
}

/// Right and wrong matches in one category.
#[derive(Default, Clone, Copy)]
struct Tally {
    right: usize,
    wrong: usize,
}

impl Tally {
    fn add(&mut self, right: bool) {
        if right {
            self.right += 1;
        } else {
            self.wrong += 1;
        }
    }
}

impl std::fmt::Display for Tally {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} / {}", self.right, self.wrong)
    }
}

#[derive(Default, Clone, Copy)]
struct Audit {
    scc_dynamic: Tally,
    scc_mismatch: Tally,
    scc_kept: Tally,
    dcv_flagged: Tally,
    dcv_removed: Tally,
}

/// The audit of one query through the localizer's stages, with `config`.
fn audit_query(map: &MapIndex, models: &QueryModels, query: &QueryImage, camera: &shared::camera::Camera, truth: &Pose, threshold_px: f64, config: &LocalizerConfig) -> Result<Audit> {
    let bundle = &map.catalog;
    let semantic_rules = SemanticRules::for_map(&bundle.labels, &bundle.network_calibration, config.semantic_rules, config);
    let depth_rules = DepthRules::for_map(&bundle.network_calibration, config.depth_rules, config);
    let mut report = QueryReport::default();
    let outputs = networks::run_networks(models, query, true, &mut report)?;
    let retrieved = candidates::retrieve(map, &outputs, config.top_k, config.retrieval_shortlist, None)?;
    let matched = candidates::match_candidates(map, models, &outputs, &retrieved, outputs.features.len(), config)?;
    let kept = candidates::rank_candidates(&matched, true, config);
    let scale = shared::image::resize_factor(camera.width, camera.height, bundle.config.max_image_size);
    let right = |m: &Correspondence| camera.project(&truth.transform(&m.point)).is_some_and(|p| (p.x - m.pixel.0).hypot(p.y - m.pixel.1) < threshold_px * scale);
    let mut audit = Audit::default();
    // SCC, judged on every 2D-3D match of the kept candidates.
    let all = correspondences::correspondences(&bundle.labels, &models.map_extractors, &outputs, &matched, &kept, None);
    for m in all.per_candidate.iter().flatten() {
        let point_label = matched[m.candidate].data.point(m.point_id as i64).map_or(shared::semantics::UNLABELED, |p| p.label);
        let verdict = semantic_rules.check(outputs.labels[m.extractor][m.query_keypoint], point_label);
        match verdict {
            SccVerdict::Dynamic => audit.scc_dynamic.add(right(m)),
            SccVerdict::LabelMismatch => audit.scc_mismatch.add(right(m)),
            SccVerdict::Keep | SccVerdict::KeptByMap => audit.scc_kept.add(right(m)),
        }
    }
    // DCV, on what SCC kept, per candidate that goes on, as the localizer does it.
    let found = correspondences::correspondences(&bundle.labels, &models.map_extractors, &outputs, &matched, &kept, Some(&semantic_rules));
    let ransac = shared::estimators::RansacOptions { max_error_px: config.pnp_threshold_px * scale, seed: config.seed, ..Default::default() };
    let with_matches: Vec<usize> = kept.iter().copied().filter(|&c| !found.per_candidate[c].is_empty()).collect();
    let poses = verification::candidate_poses(camera, &found.per_candidate, &with_matches, &ransac);
    let clustering = verification::cluster_candidates(&with_matches, &poses, true, map.scene_scale, config);
    if let (Some(depth), true) = (&outputs.depth, depth_rules.active) {
        for &c in &clustering.used {
            let Some(pose) = &poses[c] else { continue };
            let check = depth_check::depth_consistency(camera, &found.per_candidate[c], &pose.model, depth, depth_rules.threshold, &ransac, config);
            let restored: BTreeSet<usize> = check.restored.iter().copied().collect();
            for &k in &check.flagged {
                let m = &found.per_candidate[c][k];
                audit.dcv_flagged.add(right(m));
                if !restored.contains(&k) {
                    audit.dcv_removed.add(right(m));
                }
            }
        }
    }
    Ok(audit)
}

fn main() -> std::process::ExitCode {
    match run() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("match-audit: error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn run() -> Result<()> {
    let args = parse_args()?;
    let map = MapIndex::open(&args.map, shared::bundle::Retrieval::Exact)?;
    let catalog = ModelCatalog::load(&args.models)?;
    let cache = args.cache.as_deref().map(NetworkOutputCache::open).transpose()?;
    let mut config = LocalizerConfig::default();
    config.set(&args.overrides)?;
    let models = QueryModels::for_map(&map.catalog, Some(&catalog), &config, true, cache)?;
    let truth = shared::geometry::read_poses(&args.gt)?;
    let intrinsics: BTreeMap<String, shared::camera::Camera> = args.intrinsics.as_deref().map(shared::camera::read_intrinsics).transpose()?.unwrap_or_default();
    println!("Right / wrong 2D-3D matches by ground truth (reprojection within {} px at the features' resolution):\n", args.threshold_px);
    println!("| query | SCC removes as dynamic | SCC removes as label mismatch | SCC keeps | DCV flags | DCV removes |");
    println!("|---|---|---|---|---|---|");
    let mut total = Audit::default();
    for path in shared::image::list_images(&args.images)?.images {
        let name = shared::image::file_name(&path);
        let Some(pose) = truth.get(&name) else { continue };
        let bytes = std::fs::read(&path).with_context(|| format!("cannot read {}", path.display()))?;
        let image = shared::image::decode_rgb(&bytes).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        let (camera, _) = shared::localization::query_camera(&map.catalog, &name, &path, image.width(), image.height(), &intrinsics)?;
        let query = QueryImage { name: &name, image: &image, sha256: Some(sha256_hex(&bytes)), prior: None };
        let a = audit_query(&map, &models, &query, &camera, pose, args.threshold_px, &config)?;
        println!("| {name} | {} | {} | {} | {} | {} |", a.scc_dynamic, a.scc_mismatch, a.scc_kept, a.dcv_flagged, a.dcv_removed);
        for (t, x) in [(&mut total.scc_dynamic, a.scc_dynamic), (&mut total.scc_mismatch, a.scc_mismatch), (&mut total.scc_kept, a.scc_kept), (&mut total.dcv_flagged, a.dcv_flagged), (&mut total.dcv_removed, a.dcv_removed)] {
            t.right += x.right;
            t.wrong += x.wrong;
        }
    }
    println!("| all | {} | {} | {} | {} | {} |", total.scc_dynamic, total.scc_mismatch, total.scc_kept, total.dcv_flagged, total.dcv_removed);
    Ok(())
}
