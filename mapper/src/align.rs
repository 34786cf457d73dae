//! `mapper align`: a map brought into a surveyed frame by a robust similarity fitted on
//! surveyed cameras or ground control points (`shared::mapping::fit_alignment`).

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;

use shared::bundle::MapBundle;
use shared::mapping::{self, AlignmentReferences};

#[derive(Args, Debug)]
#[command(group = clap::ArgGroup::new("reference").required(true).args(["poses", "gcp"]))]
pub struct AlignArgs {
    /// The bundle to align; replaced when complete unless --out is given.
    bundle: PathBuf,
    /// Surveyed cameras: `name qw qx qy qz tx ty tz` per line (world-to-camera), any subset
    /// of the map's images; their centres are fitted.
    #[arg(long)]
    poses: Option<PathBuf>,
    /// Surveyed ground control points: `name x y z` per line.
    #[arg(long, requires = "gcp_observations")]
    gcp: Option<PathBuf>,
    /// Their pixel observations: `point image x y` per line (pixels with the centre of the
    /// top-left pixel at 0,0); each point needs at least 2 registered images.
    #[arg(long, requires = "gcp")]
    gcp_observations: Option<PathBuf>,
    /// RANSAC's inlier distance in survey units (default: 2% of the references' extent).
    #[arg(long)]
    max_error: Option<f64>,
    /// Write the aligned bundle here instead of replacing BUNDLE.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Print the alignment as JSON.
    #[arg(long)]
    json: bool,
}

pub fn run(args: AlignArgs) -> Result<()> {
    let bundle = MapBundle::open(&args.bundle)?;
    let refs: AlignmentReferences = match (&args.poses, &args.gcp, &args.gcp_observations) {
        (Some(poses), _, _) => mapping::camera_references(&bundle, &shared::geometry::read_poses(poses)?, poses),
        (None, Some(points), Some(observations)) => {
            let files = [points.clone(), observations.clone()];
            mapping::control_point_references(&bundle, &mapping::read_control_points(points)?, &mapping::read_control_observations(observations)?, &files)
        }
        _ => anyhow::bail!("give --poses, or --gcp with --gcp-observations"),
    };
    if let Some(max_error) = args.max_error {
        anyhow::ensure!(max_error > 0.0 && max_error.is_finite(), "--max-error must be a positive distance in survey units, not {max_error}");
    }
    let alignment = mapping::fit_alignment(&refs, args.max_error).with_context(|| format!("cannot align {}; the bundle was not changed", args.bundle.display()))?;
    let parent = shared::files::sha256_of_file(&args.bundle)?;
    let aligned = mapping::apply_alignment(&bundle, &alignment, parent);
    let out = args.out.as_ref().unwrap_or(&args.bundle);
    aligned.write(out).with_context(|| format!("cannot write the aligned bundle {}", out.display()))?;

    let record = &alignment.record;
    if args.json {
        println!("{}", serde_json::to_string_pretty(record)?);
        return Ok(());
    }
    for u in &refs.unusable {
        eprintln!("warning: not used: {u}");
    }
    let inliers = record.residuals.iter().filter(|r| r.inlier).count();
    println!(
        "aligned {} to {} surveyed {} ({inliers} inliers within {:.4}; references span {:.4}): scale {:.6}, wrote {}",
        args.bundle.display(),
        record.residuals.len(),
        record.reference,
        record.inlier_threshold,
        record.reference_extent,
        record.scale,
        out.display()
    );
    println!("{:<32} {:>12}  inlier", "reference", "residual");
    for r in &record.residuals {
        println!("{:<32} {:>12.6}  {}", r.name, r.residual, if r.inlier { "yes" } else { "no" });
    }
    Ok(())
}
