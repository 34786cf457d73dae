//! `mapper inspect`, `export-poses`, `export-colmap`: reading a bundle back out.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::Path;

use anyhow::Result;
use shared::bundle::{BulkStatistics, MapBundle, MapCatalog, OpenedMap};
use shared::geometry::format_pose_line;
use shared::network_calibration::NetworkCalibration;
use shared::semantics::UNLABELED;

/// The statistics `inspect --json` prints (other tools read these keys).
pub fn statistics(map: &OpenedMap, bulk: &BulkStatistics, bundle_bytes: u64) -> serde_json::Value {
    let bundle = &map.catalog;
    let points = map.table_rows.get("points3d").copied().unwrap_or(0);
    let observations = map.table_rows.get("observations").copied().unwrap_or(0);
    let mut histogram: BTreeMap<String, usize> = BTreeMap::new();
    for (&label, &n) in &bulk.points_per_label {
        let name = if label == UNLABELED { "unlabeled".to_string() } else { bundle.labels.name(label).to_string() };
        *histogram.entry(name).or_default() += n;
    }
    let labeled: usize = bulk.points_per_label.iter().filter(|(l, _)| **l != UNLABELED).map(|(_, n)| n).sum();
    let extractors: BTreeMap<String, usize> = bundle.extractors.iter().zip(&bulk.keypoints_per_extractor).map(|(rec, &n)| (rec.name.clone(), n)).collect();
    let mean = |v: f64, n: usize| if n == 0 { 0.0 } else { v / n as f64 };
    serde_json::json!({
        "schema_version": shared::bundle::SCHEMA_VERSION,
        "tool_version": bundle.tool_version,
        "created_at": bundle.created_at,
        "images": bundle.images.len(),
        "registered_images": bundle.images.iter().filter(|i| i.pose.is_some()).count(),
        "cameras": bundle.cameras.len(),
        "points3d": points,
        "observations": observations,
        "mean_track_length": mean(observations as f64, points),
        "mean_reprojection_error_px": mean(bulk.reprojection_error_sum, points),
        "labeled_points_fraction": mean(labeled as f64, points),
        "label_histogram": histogram,
        "extractors": extractors,
        "build_config": bundle.config,
        "global_descriptor": { "kind": bundle.global_descriptor_kind, "dim": bundle.global_descriptor_dim },
        "models": bundle.models,
        "bundle_bytes": bundle_bytes,
        "network_calibration": bundle.network_calibration,
        "lineage": bundle.lineage,
        "geodetic_origin": bundle.geodetic_origin(),
        "segmentation_confusion": bundle.network_calibration.segmentation.as_ref().map(|s| s.confusion()),
    })
}

/// A label's confusion is shown when it has at least this many view pairs.
const MIN_PAIRS_SHOWN: u64 = 500;

/// What the map measured of its networks, in a few lines.
fn write_calibration(out: &mut impl Write, calibration: &NetworkCalibration) -> Result<()> {
    match &calibration.segmentation {
        Some(s) => {
            let confusion = s.confusion();
            // Labels with few view pairs say little; the most confused of the others.
            let pairs: Vec<u64> = s.cooccurrence.iter().map(|row| row.iter().sum()).collect();
            let mut confused: Vec<(f64, usize, usize)> = (0..confusion.len())
                .filter(|&a| pairs[a] >= MIN_PAIRS_SHOWN)
                .flat_map(|a| (0..confusion.len()).filter(move |&b| b != a).map(move |b| (a, b)))
                .map(|(a, b)| (confusion[a][b], a, b))
                .filter(|c| c.0 >= 0.01)
                .collect();
            confused.sort_by(|x, y| y.0.total_cmp(&x.0));
            let confused: Vec<String> = confused.iter().take(6).map(|(p, a, b)| format!("{} as {} {:.0}%", s.classes[*a], s.classes[*b], 100.0 * p)).collect();
            writeln!(out, "  segmentation on this map: two views of one point agree {:.1}% ({} tracks); most confused (labels with {MIN_PAIRS_SHOWN}+ view pairs): {}", 100.0 * s.agreement_rate, s.tracks, if confused.is_empty() { "none".into() } else { confused.join(", ") })?;
            let dynamic: Vec<String> = s.dynamic_classes.iter().filter(|d| d.keypoints > 0).map(|d| format!("{} {:.2} ({} of {} keypoints)", d.name, d.relative_rate, d.on_points, d.keypoints)).collect();
            writeln!(out, "  dynamic classes on 3D points (rate relative to all keypoints; about 0 when they move): {}", if dynamic.is_empty() { "none seen".into() } else { dynamic.join(", ") })?;
        }
        None => writeln!(out, "  segmentation: not measured (no segmentation model)")?,
    }
    match &calibration.depth {
        Some(d) => writeln!(
            out,
            "  depth network on this map: median rank correlation with the points' true depths {:.2} over {} images; true-match ordinal cost p50 {:.2}, p90 {:.2}, p99 {:.2} ({} matches)",
            d.median_rank_correlation,
            d.rank_correlation.len(),
            d.true_match_cost_quantile(0.5),
            d.true_match_cost_quantile(0.9),
            d.true_match_cost_quantile(0.99),
            d.true_matches
        )?,
        None => writeln!(out, "  depth network: not measured (no depth model, or too few points per image)")?,
    }
    Ok(())
}

/// How the map came to be, one line per step.
fn write_lineage(out: &mut impl Write, lineage: &[shared::bundle::LineageEntry]) -> Result<()> {
    if lineage.is_empty() {
        return Ok(writeln!(out, "  lineage: not recorded (built before lineage was kept)")?);
    }
    writeln!(out, "  lineage:")?;
    for step in lineage {
        let operation = serde_json::to_value(step.operation)?.as_str().unwrap_or("?").to_string();
        let mut line = format!("    {} {operation} (version {})", step.date, step.tool_version);
        if let Some(parent) = &step.parent_sha256 {
            line += &format!(", from bundle sha256 {parent}");
        }
        if !step.images_added.is_empty() {
            line += &format!(", {} images added", step.images_added.len());
        }
        if !step.images_removed.is_empty() {
            line += &format!(", removed: {}", step.images_removed.join(" "));
        }
        if let Some(a) = &step.alignment {
            let inliers = a.residuals.iter().filter(|r| r.inlier).collect::<Vec<_>>();
            let worst = inliers.iter().map(|r| r.residual).fold(0.0, f64::max);
            line += &format!(", to {} {} ({} of {} inliers, largest inlier residual {worst:.4}, scale {:.6})", a.residuals.len(), a.reference, inliers.len(), a.residuals.len(), a.scale);
            if let Some(origin) = &a.geodetic_origin {
                line += &format!(", into east-north-up metres at {origin} (WGS84)");
            }
        }
        writeln!(out, "{line}")?;
    }
    Ok(())
}

/// Prints what the bundle at `path` holds. Opening reads the catalog and aggregates the
/// bulk tables; `check` first reads and checks every row of the file, as mapping does.
pub fn inspect(path: &Path, json: bool, check: bool) -> Result<()> {
    if check {
        MapBundle::open(path)?;
    }
    let map = MapCatalog::open(path)?;
    let bulk = map.features.statistics()?;
    let bytes = std::fs::metadata(path).map(|m| m.len()).unwrap_or(0);
    let stats = statistics(&map, &bulk, bytes);
    let bundle = &map.catalog;
    let mut out = std::io::stdout().lock();
    if json {
        writeln!(out, "{}", serde_json::to_string_pretty(&stats)?)?;
        return Ok(());
    }
    let s = &stats;
    writeln!(out, "map bundle {} (schema {}, built {} by version {})", path.display(), s["schema_version"], bundle.created_at, bundle.tool_version)?;
    let poses_by = match bundle.config.sfm_mode {
        shared::sfm::SfmMode::Incremental => "incremental SfM",
        shared::sfm::SfmMode::Global => "global SfM",
        shared::sfm::SfmMode::Hierarchical => "hierarchical SfM",
        shared::sfm::SfmMode::Triangulate => "the given poses",
        shared::sfm::SfmMode::Extend => "an update of the map",
    };
    writeln!(out, "  images: {} ({} registered, poses from {poses_by}), cameras: {}", s["images"], s["registered_images"], s["cameras"])?;
    writeln!(out, 
        "  3D points: {}, observations: {}, mean track length {:.2}, mean reprojection error {:.3} px",
        s["points3d"],
        s["observations"],
        s["mean_track_length"].as_f64().unwrap_or(0.0),
        s["mean_reprojection_error_px"].as_f64().unwrap_or(0.0)
    )?;
    writeln!(out, "  labeled points: {:.1}%", 100.0 * s["labeled_points_fraction"].as_f64().unwrap_or(0.0))?;
    let mut hist: Vec<(String, u64)> = s["label_histogram"].as_object().map(|o| o.iter().map(|(k, v)| (k.clone(), v.as_u64().unwrap_or(0))).collect()).unwrap_or_default();
    hist.sort_by_key(|h| std::cmp::Reverse(h.1));
    let hist: Vec<String> = hist.iter().map(|(k, v)| format!("{k} {v}")).collect();
    writeln!(out, "  labels: {}", hist.join(", "))?;
    let c = &bundle.config;
    let segmentation = c.segmentation_max_image_size.map(|m| format!(", segmentation at {m} px")).unwrap_or_default();
    writeln!(out, "  described at {} px{segmentation}, up to {} keypoints per extractor and image ({})", c.max_image_size, c.max_keypoints, c.precision.as_str())?;
    for rec in &bundle.extractors {
        writeln!(out, "  extractor {}: {} keypoints", rec.name, s["extractors"][&rec.name])?;
    }
    writeln!(out, "  global descriptor: {} ({}-d)", bundle.global_descriptor_kind, bundle.global_descriptor_dim)?;
    for m in &bundle.models {
        let ran = m.variant.as_ref().map(|v| format!(", ran as its {} variant {} (sha256 {})", m.precision.as_str(), v.name, v.sha256)).unwrap_or_default();
        writeln!(out, "  model {} ({}): sha256 {}{ran}", m.name, m.task, m.sha256)?;
    }
    write_calibration(&mut out, &bundle.network_calibration)?;
    write_lineage(&mut out, &bundle.lineage)?;
    writeln!(out, "  size: {:.1} MB", bytes as f64 / 1e6)?;
    if check {
        writeln!(out, "  check: every row of every table read and consistent")?;
    }
    Ok(())
}

/// Writes the registered images' poses, through a temporary file renamed into place.
pub fn export_poses(path: &Path, out: &Path) -> Result<()> {
    let bundle = MapBundle::open(path)?;
    let mut text = String::new();
    for im in &bundle.images {
        if let Some(p) = &im.pose {
            text += &format_pose_line(&im.name, p);
            text.push('\n');
        }
    }
    Ok(shared::files::write_atomically(out, text.as_bytes())?)
}

pub fn export_intrinsics(path: &Path, out: &Path) -> Result<()> {
    let bundle = MapBundle::open(path)?;
    let mut text = String::new();
    for im in &bundle.images {
        if let Some(c) = bundle.cameras.get(&im.camera_id) {
            text += &shared::camera::format_intrinsics_line(&im.name, c);
            text.push('\n');
        }
    }
    Ok(shared::files::write_atomically(out, text.as_bytes())?)
}

pub fn export_colmap(path: &Path, out: &Path) -> Result<()> {
    let bundle = MapBundle::open(path)?;
    shared::mapping::to_colmap(&bundle).write_text(out)?;
    Ok(())
}
