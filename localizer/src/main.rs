//! `localizer`: query images against a map bundle (paper modules ii and iii), and the
//! evaluation of localized poses against ground truth.
//!
mod eval;
mod field;
mod metrics;
mod query;
mod serve;
mod timings;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(version, about = "Localize query images against a semantic map bundle, and evaluate poses")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Localize query images against a map bundle (retrieval, SCW, SCC, clustering, weighted RANSAC, DCV).
    Query(Box<query::QueryArgs>),
    /// Serve localization over HTTP with the map and networks loaded once: POST /localize
    /// (an image; JSON answer), GET /health, GET /metrics (Prometheus).
    Serve(Box<serve::ServeArgs>),
    /// Fraction of ground-truth queries localized within (metres, degrees) thresholds.
    Eval {
        /// Estimated poses, `name qw qx qy qz tx ty tz` (world-to-camera). Several files
        /// (runs with other seeds, say) give each figure as the median over the runs with
        /// their range.
        #[arg(long, num_args = 1.., required = true)]
        poses: Vec<PathBuf>,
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
    /// Median seconds per stage over the queries of `localizer query --report` files.
    Timings {
        #[arg(long, num_args = 1.., required = true)]
        reports: Vec<PathBuf>,
        /// Print one Markdown table row labelled NAME: `| NAME | queries | total | stages |`.
        #[arg(long, value_name = "NAME")]
        row: Option<String>,
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Query(args) => query::run(*args),
        Command::Serve(args) => serve::run(*args),
        Command::Eval { poses, gt, thresholds, json, row, align_to_map, relative } => eval::run(eval::EvalArgs {
            poses: &poses,
            gt: &gt,
            thresholds: &thresholds,
            json,
            row: row.as_deref(),
            align_to_map: align_to_map.as_ref(),
            relative,
        }),
        Command::Timings { reports, row } => timings::run(&reports, row.as_deref()),
    };
    shared::cli::exit_code("localizer", result)
}
