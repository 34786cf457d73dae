//! `mapper changes OLD NEW`: which parts of a map's scene the new images of a later map
//! of the same place look at but no longer see (`shared::mapping::scene_changes`), as a
//! summary, a JSON report and a picture per changed view. `mapper update --changes`
//! writes the same for the map it updated.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::Args;

use shared::bundle::MapBundle;
use shared::mapping::{self, ChangeReport, ChangeSettings, PointFate};
use shared::viz::{points_figure, CYAN, RED};

#[derive(Args, Debug)]
pub struct ChangesArgs {
    /// The earlier map.
    old: PathBuf,
    /// A later map of the same place in the same frame (`mapper update` of OLD, or a map
    /// built at poses in OLD's frame) with images OLD does not have.
    new: PathBuf,
    /// Folder for changes.json and one picture per changed view (OLD's image, its vanished
    /// points in red, kept ones in cyan).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Print the report as JSON.
    #[arg(long)]
    json: bool,
}

pub fn run(args: ChangesArgs) -> Result<()> {
    let old = MapBundle::open(&args.old)?;
    let new = MapBundle::open(&args.new)?;
    let report = mapping::scene_changes(&old, &new, &ChangeSettings::default()).with_context(|| format!("cannot compare {} with {}", args.old.display(), args.new.display()))?;
    let text = if args.json { serde_json::to_string_pretty(&report)? + "\n" } else { summary(&report) };
    // A reader that stops early (`| head`) is not an error.
    if let Err(e) = std::io::Write::write_all(&mut std::io::stdout().lock(), text.as_bytes()) {
        if e.kind() != std::io::ErrorKind::BrokenPipe {
            return Err(e).context("cannot write to standard output");
        }
    }
    if let Some(dir) = &args.out {
        write_changes(&report, &old, dir)?;
        if !args.json {
            eprintln!("wrote {} and {} pictures", dir.join("changes.json").display(), report.changed_views().count());
        }
    }
    Ok(())
}

/// A few lines for people: what was compared, the changed areas, the changed views.
pub fn summary(report: &ChangeReport) -> String {
    let mut s = format!(
        "compared {} of {} old points with {} new views ({} points of dynamic objects not asked): {} vanished; {:.0} % of all trials missed; {} neighbourhoods of radius {:.2} (map units) judged\n",
        report.points_expected,
        report.points,
        report.new_views.len(),
        report.points_dynamic,
        report.points_vanished,
        100.0 * report.baseline_vanished_fraction,
        report.neighbourhoods_judged,
        report.neighbourhood_radius
    );
    s.push_str(&format!("{} changed areas; {} of {} old views changed\n", report.areas.len(), report.changed_views().count(), report.views.len()));
    for a in &report.areas {
        s.push_str(&format!(
            "changed area {}: {} of {} points vanished ({:.0} %), around ({:.2}, {:.2}, {:.2}), x {:.2}..{:.2}, y {:.2}..{:.2}, z {:.2}..{:.2}; seen by {}\n",
            a.id,
            a.vanished,
            a.expected,
            100.0 * a.vanished_fraction,
            a.centroid[0],
            a.centroid[1],
            a.centroid[2],
            a.min[0],
            a.max[0],
            a.min[1],
            a.max[1],
            a.min[2],
            a.max[2],
            a.views.join(", ")
        ));
    }
    for v in &report.views {
        let fraction = v.vanished_fraction.map_or("not covered".to_string(), |f| format!("{:.0} % vanished", 100.0 * f));
        s.push_str(&format!("  {}: {} of {} expected points vanished ({fraction}){}\n", v.name, v.vanished, v.expected, if v.changed { ", changed" } else { "" }));
    }
    s
}

/// changes.json and, per changed view, `<stem>_changes.png` in `dir`.
pub fn write_changes(report: &ChangeReport, old: &MapBundle, dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    shared::files::write_atomically(&dir.join("changes.json"), (serde_json::to_string_pretty(report)? + "\n").as_bytes())?;
    let paths = old.image_paths();
    for (i, view) in report.views.iter().enumerate().filter(|(_, v)| v.changed) {
        let im = &old.images[i];
        let path = &paths[&im.name];
        let image = shared::image::load_rgb(path).with_context(|| format!("cannot draw the changes of {}: its image is not readable", im.name))?;
        let mut points = Vec::new();
        for f in &old.features[i] {
            for (k, &p) in f.point_ids.iter().enumerate() {
                let colour = match usize::try_from(p).ok().and_then(|p| report.fates.get(p)) {
                    Some(PointFate::Vanished) => RED,
                    Some(PointFate::Kept) => CYAN,
                    _ => continue,
                };
                let kp = &f.features.keypoints[k];
                points.push(((kp.x, kp.y), colour));
            }
        }
        let stem = Path::new(&view.name).file_stem().map_or_else(|| view.name.clone(), |s| s.to_string_lossy().into_owned());
        let out = dir.join(format!("{stem}_changes.png"));
        shared::image::save_png(&points_figure(&image, &points), &out)?;
    }
    Ok(())
}
