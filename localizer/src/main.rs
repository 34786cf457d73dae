//! `localizer`: query images against a map bundle (paper modules ii and iii), and the
//! evaluation of localized poses against ground truth.
//!
mod query;

use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{bail, Result};
use clap::{Parser, Subcommand};
use shared::evaluation::{evaluate_poses, parse_thresholds};
use shared::geometry::read_poses;

#[derive(Parser)]
#[command(version, about = "Localize query images against a semantic map bundle, and evaluate poses")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Localize query images against a map bundle (retrieval, SCW, SCC, clustering, weighted RANSAC, DCV).
    Query(query::QueryArgs),
    /// Fraction of ground-truth queries localized within (metres, degrees) thresholds.
    Eval {
        /// Estimated poses, `name qw qx qy qz tx ty tz` (world-to-camera).
        #[arg(long)]
        poses: PathBuf,
        /// Ground-truth poses in the same format.
        #[arg(long)]
        gt: PathBuf,
        /// `metres,degrees` pairs separated by `;`.
        #[arg(long, default_value = "0.25,2;0.5,5;5,10")]
        thresholds: String,
        #[arg(long)]
        json: bool,
        /// Evaluate in the frame of this map bundle: the ground truth (e.g. poses from a
        /// reconstruction of all images) is brought into the map's frame by the 7-DoF
        /// similarity that best maps its camera centres of the map's registered images onto
        /// the map's; only images that are not in the map are evaluated.
        #[arg(long, value_name = "BUNDLE")]
        align_to_map: Option<PathBuf>,
        /// With --align-to-map: position errors and metre thresholds become fractions of
        /// the map's scene scale (median camera-to-point distance).
        #[arg(long, requires = "align_to_map")]
        relative: bool,
        /// Print one Markdown table row labelled NAME (for ablation tables).
        #[arg(long, value_name = "NAME")]
        row: Option<String>,
    },
}

struct EvalArgs<'a> {
    poses: &'a PathBuf,
    gt: &'a PathBuf,
    thresholds: &'a str,
    json: bool,
    row: Option<&'a str>,
    align_to_map: Option<&'a PathBuf>,
    relative: bool,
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

fn eval(a: EvalArgs<'_>) -> Result<()> {
    let EvalArgs { poses, gt, thresholds, json, row, align_to_map, relative } = a;
    let Some(thresholds) = parse_thresholds(thresholds) else {
        bail!("--thresholds must be `metres,degrees` pairs separated by `;`, e.g. \"0.25,2;0.5,5;5,10\", not '{thresholds}'");
    };
    let mut estimates = read_poses(poses)?;
    if row.is_some() && json {
        bail!("--row and --json are alternatives");
    }
    let mut truth = read_poses(gt)?;
    let mut alignment: Option<Alignment> = None;
    if truth.is_empty() {
        bail!("the ground-truth file {} holds no poses", gt.display());
    }
    if let Some(bundle_path) = align_to_map {
        let bundle = shared::bundle::MapBundle::open(bundle_path)?;
        let registered: Vec<(&str, shared::geometry::Pose)> = bundle.images.iter().filter_map(|i| Some((i.name.as_str(), i.pose?))).collect();
        let common: Vec<&(&str, shared::geometry::Pose)> = registered.iter().filter(|(n, _)| truth.contains_key(*n)).collect();
        let from: Vec<_> = common.iter().map(|(n, _)| truth[*n].center()).collect();
        let to: Vec<_> = common.iter().map(|(_, p)| p.center()).collect();
        let Some(sim) = shared::geometry::fit_similarity(&from, &to) else {
            bail!("cannot align {} to {}: they share only {} registered images (need 3 not on a line)", gt.display(), bundle_path.display(), common.len());
        };
        // How well the shared cameras agree after the fit bounds how precise the transferred
        // ground truth can be: a held-out camera is extrapolated from these.
        let scale = bundle.scene_scale();
        let mut residuals: Vec<f64> = from.iter().zip(&to).map(|(f, t)| (sim.apply(f) - t).norm() / scale).collect();
        residuals.sort_by(f64::total_cmp);
        alignment = Some(Alignment {
            shared_cameras: residuals.len(),
            scene_scale: scale,
            median_camera_residual_fraction: residuals[residuals.len() / 2],
            max_camera_residual_fraction: residuals[residuals.len() - 1],
        });
        let in_map: std::collections::BTreeSet<&str> = bundle.images.iter().map(|i| i.name.as_str()).collect();
        truth = truth.into_iter().filter(|(n, _)| !in_map.contains(n.as_str())).map(|(n, p)| (n, sim.transform_pose(&p))).collect();
        if relative {
            // Dividing every world coordinate by the scale turns metres into fractions of the scene.
            let shrink = |p: &shared::geometry::Pose| shared::geometry::Pose { rotation: p.rotation, translation: p.translation / scale };
            estimates = estimates.iter().map(|(n, p)| (n.clone(), shrink(p))).collect();
            truth = truth.iter().map(|(n, p)| (n.clone(), shrink(p))).collect();
        }
        if truth.is_empty() {
            bail!("after alignment no ground-truth image is left to evaluate: every image of {} is in the map", gt.display());
        }
    }
    let ev = evaluate_poses(&estimates, &truth, &thresholds);
    let mut out = std::io::stdout().lock();
    if json {
        let mut value = serde_json::to_value(&ev)?;
        if let (Some(a), Some(obj)) = (alignment, value.as_object_mut()) {
            obj.insert("alignment".into(), serde_json::to_value(a)?);
        }
        writeln!(out, "{}", serde_json::to_string_pretty(&value)?)?;
    } else if let Some(name) = row {
        let cells: Vec<String> = ev.recall.iter().map(|r| format!("{:.1}", 100.0 * r.fraction)).collect();
        writeln!(
            out,
            "| {name} | {} | {:.3} | {:.3} | {} |",
            cells.join(" | "),
            ev.median_position_error_m,
            ev.median_rotation_error_deg,
            ev.missing
        )?;
    } else {
        // With --relative, distances are fractions of the map's scene scale, not metres.
        let unit = if relative { "x scene scale" } else { "m" };
        for r in &ev.recall {
            writeln!(out, "({:.2} {unit}, {:.1} deg): {:.1}%", r.meters, r.degrees, 100.0 * r.fraction)?;
        }
        writeln!(
            out,
            "median errors: {:.3} {unit}, {:.3} deg over {} localized; {} of {} missing",
            ev.median_position_error_m,
            ev.median_rotation_error_deg,
            ev.total - ev.missing,
            ev.missing,
            ev.total
        )?;
        if let Some(a) = alignment {
            writeln!(
                out,
                "alignment to the map: {} shared cameras, residual median {:.4} / max {:.4} of the scene scale",
                a.shared_cameras, a.median_camera_residual_fraction, a.max_camera_residual_fraction
            )?;
        }
    }
    Ok(())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Query(args) => query::run(args),
        Command::Eval { poses, gt, thresholds, json, row, align_to_map, relative } => eval(EvalArgs {
            poses: &poses,
            gt: &gt,
            thresholds: &thresholds,
            json,
            row: row.as_deref(),
            align_to_map: align_to_map.as_ref(),
            relative,
        }),
    };
    shared::cli::exit_code("localizer", result)
}
