//! `mapper align`: a map brought into a surveyed frame by a robust similarity fitted on
//! surveyed cameras or ground control points (`shared::mapping::fit_alignment`).

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;

use shared::bundle::MapBundle;
use shared::mapping::{self, AlignmentReferences};

#[derive(Args, Debug)]
#[command(group = clap::ArgGroup::new("reference").required(true).args(["poses", "gcp", "exif_gps"]))]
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
    /// The GPS fixes in the map photos' EXIF: each registered camera fitted to its
    /// photo's fix. The map becomes georeferenced, in east-north-up metres at the fixes'
    /// mean position.
    #[arg(long)]
    exif_gps: bool,
    /// With --exif-gps: the folder of the map's photos (default: where the map recorded
    /// them).
    #[arg(long, requires = "exif_gps")]
    photos: Option<PathBuf>,
    /// RANSAC's inlier distance in survey units (default: 2% of the references' extent;
    /// with --exif-gps, 3 times the fixes' median reported accuracy, else 15 m).
    #[arg(long)]
    max_error: Option<f64>,
    /// `LAT,LON[,ALT]`: the survey's frame is the local east-north-up frame (metres; X
    /// east, Y north, Z up) at this WGS84 point. The aligned map is then georeferenced:
    /// the localizer turns a query's EXIF GPS fix, or a phone's geolocation, into a
    /// position prior in it.
    #[arg(long, value_name = "LAT,LON[,ALT]", allow_hyphen_values = true)]
    geodetic_origin: Option<shared::georeference::GeodeticPoint>,
    /// Write the aligned bundle here instead of replacing BUNDLE.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Print the alignment as JSON.
    #[arg(long)]
    json: bool,
}

pub fn run(args: AlignArgs) -> Result<()> {
    let bundle = MapBundle::open(&args.bundle)?;
    // The references, the frame they are in on the Earth, and RANSAC's default distance
    // when it is not the references' extent's.
    let (refs, geodetic_origin, default_threshold): (AlignmentReferences, _, _) = match (&args.poses, &args.gcp, &args.gcp_observations) {
        _ if args.exif_gps => {
            anyhow::ensure!(args.geodetic_origin.is_none(), "--exif-gps places the map at its photos' fixes: it takes no --geodetic-origin");
            let photos = match &args.photos {
                Some(dir) => bundle.images.iter().map(|im| (im.name.clone(), dir.join(&im.name))).collect(),
                None => bundle.image_paths(),
            };
            let shown = args.photos.clone().unwrap_or_else(|| bundle.config.images_folder.clone());
            let gps = mapping::gps_references(&bundle, &photos, &shown);
            (gps.refs, gps.origin, Some(gps.inlier_threshold))
        }
        (Some(poses), _, _) => (mapping::camera_references(&bundle, &shared::geometry::read_poses(poses)?, poses), args.geodetic_origin, None),
        (None, Some(points), Some(observations)) => {
            let files = [points.clone(), observations.clone()];
            let refs = mapping::control_point_references(&bundle, &mapping::read_control_points(points)?, &mapping::read_control_observations(observations)?, &files);
            (refs, args.geodetic_origin, None)
        }
        _ => anyhow::bail!("give --poses, --exif-gps, or --gcp with --gcp-observations"),
    };
    if let Some(max_error) = args.max_error {
        anyhow::ensure!(max_error > 0.0 && max_error.is_finite(), "--max-error must be a positive distance in survey units, not {max_error}");
    }
    let alignment = mapping::fit_alignment(&refs, args.max_error.or(default_threshold), geodetic_origin).with_context(|| format!("cannot align {}; the bundle was not changed", args.bundle.display()))?;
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
    if let Some(origin) = &record.geodetic_origin {
        println!("the map's frame is now east-north-up metres at {origin} (WGS84 latitude, longitude, altitude): it is georeferenced");
    }
    println!("{:<32} {:>12}  inlier", "reference", "residual");
    for r in &record.residuals {
        println!("{:<32} {:>12.6}  {}", r.name, r.residual, if r.inlier { "yes" } else { "no" });
    }
    Ok(())
}
