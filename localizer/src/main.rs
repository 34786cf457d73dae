//! `localizer`: query images against a map bundle (paper modules ii and iii), and the
//! evaluation of localized poses against ground truth.
//!
mod query;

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
        /// Print one Markdown table row labelled NAME (for ablation tables).
        #[arg(long, value_name = "NAME")]
        row: Option<String>,
    },
}

fn eval(poses: &PathBuf, gt: &PathBuf, thresholds: &str, json: bool, row: Option<&str>) -> Result<()> {
    let Some(thresholds) = parse_thresholds(thresholds) else {
        bail!("--thresholds must be `metres,degrees` pairs separated by `;`, e.g. \"0.25,2;0.5,5;5,10\", not '{thresholds}'");
    };
    let estimates = read_poses(poses)?;
    let truth = read_poses(gt)?;
    if truth.is_empty() {
        bail!("the ground-truth file {} holds no poses", gt.display());
    }
    let ev = evaluate_poses(&estimates, &truth, &thresholds);
    if json {
        println!("{}", serde_json::to_string_pretty(&ev)?);
    } else if let Some(name) = row {
        let cells: Vec<String> = ev.recall.iter().map(|r| format!("{:.1}", 100.0 * r.fraction)).collect();
        println!(
            "| {name} | {} | {:.3} | {:.3} | {} |",
            cells.join(" | "),
            ev.median_position_error_m,
            ev.median_rotation_error_deg,
            ev.missing
        );
    } else {
        for r in &ev.recall {
            println!("({:.2} m, {:.1} deg): {:.1}%", r.meters, r.degrees, 100.0 * r.fraction);
        }
        println!(
            "median errors: {:.3} m, {:.3} deg over {} localized; {} of {} missing",
            ev.median_position_error_m,
            ev.median_rotation_error_deg,
            ev.total - ev.missing,
            ev.missing,
            ev.total
        );
    }
    Ok(())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Query(args) => query::run(args),
        Command::Eval { poses, gt, thresholds, json, row } => eval(&poses, &gt, &thresholds, json, row.as_deref()),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("localizer: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
