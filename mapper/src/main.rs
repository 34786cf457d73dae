//! `mapper`: database images to one semantic map bundle (paper module i), and tools to
//! inspect and export bundles. The stages live in the `shared` crate; this binary
//! parses arguments, wires the stages together and reports progress.

mod align;
mod build;
mod changes;
mod distributed;
mod inspect;
mod update;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(version, about = "Build semantic map bundles from database images, inspect and export them")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Extract features, run COLMAP, label the 3D points, write one SQLite bundle.
    Build(Box<build::BuildArgs>),
    /// Run the networks on some of a map's images into a cache of their own (a task of a
    /// distributed build, scripts/ray_map.py).
    Describe(Box<distributed::DescribeArgs>),
    /// Match one share of a map's image pairs into a cache of their own, the pairs chosen
    /// from a merged cache as `build` chooses them (a task of a distributed build).
    Match(Box<distributed::MatchArgs>),
    /// Unite network-output caches written apart into one, for `build --cache`.
    MergeCaches(distributed::MergeCachesArgs),
    /// Change a map after a scene change without moving it: register new images into it
    /// (its poses and cameras fixed), retire removed ones and the points only they saw.
    Update(Box<update::UpdateArgs>),
    /// Which parts of a map's scene a later map of the same place sees no more: per old
    /// view the fraction of its points the new views should see but do not, changed areas,
    /// a JSON report and pictures.
    Changes(changes::ChangesArgs),
    /// Bring a map into a surveyed frame: a robust similarity fitted on surveyed cameras or
    /// ground control points, applied to every pose and point (residuals printed and stored).
    Align(align::AlignArgs),
    /// Print a bundle's contents and statistics.
    Inspect {
        bundle: PathBuf,
        /// Machine-readable output.
        #[arg(long)]
        json: bool,
        /// Read and check every row of every table (the SQLite file's integrity, blob
        /// lengths, ids, what the tables say about each other), not only the catalog
        /// that queries read when they open the map.
        #[arg(long)]
        check: bool,
    },
    /// Write the registered images' poses (`name qw qx qy qz tx ty tz`, world-to-camera).
    ExportPoses {
        bundle: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
    /// Write the images' cameras (as refined by SfM) in the intrinsics file format.
    ExportIntrinsics {
        bundle: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
    /// Write the bundle's reconstruction as a COLMAP text model (cameras, images, points3D).
    ExportColmap {
        bundle: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Build(args) => build::run(*args),
        Command::Describe(args) => distributed::describe(*args),
        Command::Match(args) => distributed::match_pairs(*args),
        Command::MergeCaches(args) => distributed::merge_caches(args),
        Command::Align(args) => align::run(args),
        Command::Changes(args) => changes::run(args),
        Command::Update(args) => update::run(*args),
        Command::Inspect { bundle, json, check } => inspect::inspect(&bundle, json, check),
        Command::ExportPoses { bundle, out } => inspect::export_poses(&bundle, &out),
        Command::ExportColmap { bundle, out } => inspect::export_colmap(&bundle, &out),
        Command::ExportIntrinsics { bundle, out } => inspect::export_intrinsics(&bundle, &out),
    };
    shared::cli::exit_code("mapper", result)
}
