//! `localizer eval`: recall at (metres, degrees) thresholds and median errors of estimated
//! poses against ground truth, optionally in a map's frame, over one run or several.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::PathBuf;

use anyhow::{bail, Result};
use shared::bundle::{MapCatalog, OpenedMap};
use shared::evaluation::{evaluate_poses, median, parse_thresholds, PoseEvaluation};
use shared::geometry::{read_poses, Pose};

pub struct EvalArgs<'a> {
    pub poses: &'a [PathBuf],
    pub gt: &'a PathBuf,
    pub thresholds: &'a str,
    pub json: bool,
    pub row: Option<&'a str>,
    pub align_to_map: Option<&'a PathBuf>,
    pub relative: bool,
}

/// How well the shared cameras agree after `--align-to-map`, residuals as fractions of the
/// map's scene scale.
#[derive(serde::Serialize)]
struct Alignment {
    shared_cameras: usize,
    scene_scale: f64,
    median_camera_residual_fraction: f64,
    max_camera_residual_fraction: f64,
}

/// The ground truth brought into the frame of the map `bundle_path` by the similarity
/// fitted on the cameras both have; only images that are not in the map are kept.
/// Returns it with the alignment's figures and the map's scene scale.
fn align_to_map(truth: BTreeMap<String, Pose>, gt: &std::path::Path, bundle_path: &std::path::Path) -> Result<(BTreeMap<String, Pose>, Alignment)> {
    let OpenedMap { catalog: bundle, scene_scale, .. } = MapCatalog::open(bundle_path)?;
    let common: Vec<(&str, Pose)> = bundle.images.iter().filter_map(|i| Some((i.name.as_str(), i.pose?))).filter(|(n, _)| truth.contains_key(*n)).collect();
    let from: Vec<_> = common.iter().map(|(n, _)| truth[*n].center()).collect();
    let to: Vec<_> = common.iter().map(|(_, p)| p.center()).collect();
    let Some(sim) = shared::geometry::fit_similarity(&from, &to) else {
        bail!("cannot align {} to {}: they share only {} registered images (need 3 not on a line)", gt.display(), bundle_path.display(), common.len());
    };
    // How well the shared cameras agree after the fit bounds how precise the transferred
    // ground truth can be: a held-out camera is extrapolated from these.
    let scale = scene_scale;
    let mut residuals: Vec<f64> = from.iter().zip(&to).map(|(f, t)| (sim.apply(f) - t).norm() / scale).collect();
    residuals.sort_by(f64::total_cmp);
    let alignment = Alignment {
        shared_cameras: residuals.len(),
        scene_scale: scale,
        median_camera_residual_fraction: residuals[residuals.len() / 2],
        max_camera_residual_fraction: residuals[residuals.len() - 1],
    };
    let in_map: std::collections::BTreeSet<&str> = bundle.images.iter().map(|i| i.name.as_str()).collect();
    let truth: BTreeMap<String, Pose> = truth.into_iter().filter(|(n, _)| !in_map.contains(n.as_str())).map(|(n, p)| (n, sim.transform_pose(&p))).collect();
    if truth.is_empty() {
        bail!("after alignment no ground-truth image is left to evaluate: every image of {} is in the map", gt.display());
    }
    Ok((truth, alignment))
}

/// `value` when every run agrees, else `median [min-max]` over the runs.
fn spread(values: &[f64], digits: usize) -> String {
    let (lo, hi) = values.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &v| (lo.min(v), hi.max(v)));
    let m = median(values.to_vec());
    if format!("{lo:.digits$}") == format!("{hi:.digits$}") {
        format!("{m:.digits$}")
    } else {
        format!("{m:.digits$} [{lo:.digits$}-{hi:.digits$}]")
    }
}

pub fn run(a: EvalArgs<'_>) -> Result<()> {
    let EvalArgs { poses, gt, thresholds, json, row, align_to_map: map, relative } = a;
    let Some(thresholds) = parse_thresholds(thresholds) else {
        bail!("--thresholds must be `metres,degrees` pairs separated by `;`, e.g. \"0.25,2;0.5,5;5,10\", not '{thresholds}'");
    };
    if row.is_some() && json {
        bail!("--row and --json are alternatives");
    }
    let mut truth = read_poses(gt)?;
    if truth.is_empty() {
        bail!("the ground-truth file {} holds no poses", gt.display());
    }
    let mut alignment = None;
    if let Some(bundle_path) = map {
        let (aligned, a) = align_to_map(truth, gt, bundle_path)?;
        truth = aligned;
        alignment = Some(a);
    }
    // With --relative, dividing every world coordinate by the scale turns metres into
    // fractions of the scene.
    let scale = alignment.as_ref().filter(|_| relative).map(|a| a.scene_scale).unwrap_or(1.0);
    let shrink = |poses: BTreeMap<String, Pose>| -> BTreeMap<String, Pose> { poses.into_iter().map(|(n, p)| (n, Pose { rotation: p.rotation, translation: p.translation / scale })).collect() };
    truth = shrink(truth);
    let runs: Vec<PoseEvaluation> = poses.iter().map(|p| Ok(evaluate_poses(&shrink(read_poses(p)?), &truth, &thresholds))).collect::<Result<_>>()?;
    let mut out = std::io::stdout().lock();
    let unit = if relative { "x scene scale" } else { "m" };
    if json {
        let mut value = if runs.len() == 1 { serde_json::to_value(&runs[0])? } else { serde_json::json!({ "runs": runs }) };
        if let (Some(a), Some(obj)) = (alignment, value.as_object_mut()) {
            obj.insert("alignment".into(), serde_json::to_value(a)?);
        }
        writeln!(out, "{}", serde_json::to_string_pretty(&value)?)?;
        return Ok(());
    }
    let over = |f: &dyn Fn(&PoseEvaluation) -> f64, digits: usize| spread(&runs.iter().map(f).collect::<Vec<_>>(), digits);
    let recall: Vec<String> = (0..thresholds.len()).map(|t| over(&|e| 100.0 * e.recall[t].fraction, 1)).collect();
    let (position, rotation, missing) = (over(&|e| e.median_position_error_m, 4), over(&|e| e.median_rotation_error_deg, 3), over(&|e| e.missing as f64, 0));
    if let Some(name) = row {
        writeln!(out, "| {name} | {} | {position} | {rotation} | {missing} |", recall.join(" | "))?;
        return Ok(());
    }
    if runs.len() > 1 {
        writeln!(out, "over {} runs: median [min-max]", runs.len())?;
    }
    for ((m, d), r) in thresholds.iter().zip(&recall) {
        writeln!(out, "({m:.2} {unit}, {d:.1} deg): {r}%")?;
    }
    let total = runs[0].total;
    let (largest, rms) = (over(&|e| e.max_position_error_m, 4), over(&|e| e.rms_position_error_m, 4));
    writeln!(out, "median errors: {position} {unit}, {rotation} deg (largest position error {largest} {unit}, root mean square {rms} {unit}); {missing} of {total} missing")?;
    if let Some(a) = alignment {
        writeln!(
            out,
            "alignment to the map: {} shared cameras, residual median {:.4} / max {:.4} of the scene scale",
            a.shared_cameras, a.median_camera_residual_fraction, a.max_camera_residual_fraction
        )?;
    }
    Ok(())
}
