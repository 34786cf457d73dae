//! `mapper update`: a map changed after a scene change without moving it: new images
//! registered into the existing reconstruction (its poses and cameras fixed), removed
//! images retired with the points only they observed (`shared::mapping::plan_update`,
//! `kept_model`, `hold_unchanged`).

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{bail, ensure, Context, Result};
use clap::Args;

use shared::bundle::{LineageEntry, LineageOperation, MapBundle};
use shared::camera::{read_intrinsics, Camera};
use shared::cli;
use shared::image::file_name;
use shared::mapping::{self, KnownPoses, MapSettings, MappingModels, PairSelection, SfmStart};
use shared::model_runtime::ModelCatalog;

use crate::build::{describe_with_progress, reconstruct_with_progress, WorkArgs};

#[derive(Args, Debug)]
pub struct UpdateArgs {
    /// The map to update; replaced when the update is complete unless --out is given.
    bundle: PathBuf,
    /// Folder of new images to register into the map.
    #[arg(long)]
    add: Option<PathBuf>,
    /// Names of map images to remove (as `mapper inspect` lists them).
    #[arg(long, num_args = 1..)]
    remove: Vec<String>,
    /// A file with one image name to remove per line (`#` comments).
    #[arg(long)]
    remove_list: Option<PathBuf>,
    /// Write the updated map here instead of replacing BUNDLE.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Folder of the map's own images (default: the folder it was built from, as recorded
    /// in the bundle); their features come from the cache.
    #[arg(long)]
    map_images: Option<PathBuf>,
    /// Models directory (else SEMLOC_MODELS): the map's models, or their variants.
    #[arg(long)]
    models: Option<PathBuf>,
    /// `name MODEL width height params...` for new images, used as given.
    #[arg(long)]
    intrinsics: Option<PathBuf>,
    /// `name qw qx qy qz tx ty tz` (world-to-camera, in the map's frame) for every new
    /// image: surveyed poses, used as given (points are triangulated at them) instead of
    /// registering the new images by SfM.
    #[arg(long)]
    poses: Option<PathBuf>,
    /// Write what changed (changes.json and a picture per changed view, as `mapper
    /// changes`) to this folder.
    #[arg(long)]
    changes: Option<PathBuf>,
    #[command(flatten)]
    work: WorkArgs,
}

/// What an update did, for people and (`--report`) for tools.
#[derive(serde::Serialize)]
struct UpdateReport {
    bundle: PathBuf,
    parent_sha256: String,
    images_kept: usize,
    images_added: Vec<String>,
    /// New images COLMAP could not register (they stay in the map, unregistered).
    images_not_registered: Vec<String>,
    images_removed: Vec<String>,
    points_retired: usize,
    points_before: usize,
    points_after: usize,
    held: mapping::HeldMap,
    pairs_matched: usize,
    /// Map images in at least one of those pairs (the others only carry their points).
    map_images_paired: usize,
    /// What the new images no longer see of the map (`mapper changes`), when images were added.
    changed_areas: Option<usize>,
    changed_views: Vec<String>,
    stage_seconds: BTreeMap<String, f64>,
    total_seconds: f64,
}

pub fn run(args: UpdateArgs) -> Result<()> {
    let mut clock = cli::StageClock::default();
    let say = |msg: String| if !args.work.quiet { eprintln!("{msg}") };
    let old = MapBundle::open(&args.bundle)?;
    let parent_sha256 = shared::files::sha256_of_file(&args.bundle)?;

    let mut remove = args.remove.clone();
    if let Some(list) = &args.remove_list {
        remove.extend(shared::files::read_records(list)?.into_iter().filter_map(|(_, fields)| fields.into_iter().next()));
    }
    let added_paths = match &args.add {
        Some(dir) => {
            let folder = shared::image::list_images(dir)?;
            if folder.images.is_empty() {
                bail!("{} holds no images to add", dir.display());
            }
            folder.images
        }
        None => Vec::new(),
    };
    let added_names: Vec<String> = added_paths.iter().map(|p| file_name(p)).collect();
    let new_poses = match &args.poses {
        Some(file) => {
            ensure!(args.add.is_some(), "--poses gives the poses of new images: pass them with --add");
            let poses = shared::geometry::read_poses(file)?;
            let missing: Vec<&str> = added_names.iter().map(String::as_str).filter(|n| !poses.contains_key(*n)).collect();
            if !missing.is_empty() {
                bail!("{} new images have no pose in {} (e.g. {}): give a pose for every image of --add, or leave --poses out to register them by SfM", missing.len(), file.display(), missing[0]);
            }
            Some(KnownPoses { file: file.clone(), poses })
        }
        None => None,
    };
    let plan = mapping::plan_update(&old, &remove, &added_names).with_context(|| format!("cannot update {}; it was not changed", args.bundle.display()))?;

    // The map's own images, where the build or update that added each found it (or all in
    // --map-images); each must be the file the map was built with.
    let recorded = old.image_paths();
    let kept_paths: Vec<PathBuf> = plan
        .kept
        .iter()
        .map(|&i| match &args.map_images {
            Some(dir) => dir.join(&old.images[i].name),
            None => recorded[&old.images[i].name].clone(),
        })
        .collect();
    if let Some(missing) = kept_paths.iter().find(|p| !p.is_file()) {
        bail!("the map's image {} is missing: the map's images must stay where they were added from (or pass --map-images with one folder that holds them all)", missing.display());
    }

    let catalog = ModelCatalog::resolve_dir(args.models.as_deref()).map(|d| ModelCatalog::load(&d)).transpose()?;
    let settings = MapSettings { images_folder: old.config.images_folder.clone(), extraction: old.config.extraction(), pairs: old.config.pairs.parse::<PairSelection>().map_err(anyhow::Error::msg)?, vlad_words: old.config.vlad_words };
    let models = MappingModels::load(catalog.as_ref(), &old.config.extractors, &settings.extraction)?;
    mapping::check_same_models(&old, &models)?;
    let out = args.out.clone().unwrap_or_else(|| args.bundle.clone());
    let cache = args.work.open_cache(&out)?;
    clock.done("load models");

    // Kept images are described with the map's cameras, new ones as `build` would.
    let mut intrinsics: BTreeMap<String, Camera> = args.intrinsics.as_deref().map(read_intrinsics).transpose()?.unwrap_or_default();
    for &i in &plan.kept {
        let im = &old.images[i];
        intrinsics.insert(im.name.clone(), old.cameras[&im.camera_id].clone());
    }
    say(format!("updating {}: {} images kept, {} removed, {} to add, with {models}", args.bundle.display(), plan.kept.len(), plan.removed.len(), plan.added.len()));
    let kept = describe_with_progress(&models, &cache, &kept_paths, &intrinsics, args.work.quiet)?;
    ensure!(kept.unreadable.is_empty(), "map images that are no longer readable: {} (remove them with --remove)", kept.unreadable.join(", "));
    let mut images = kept.images;
    for (k, (im, &i)) in images.iter_mut().zip(&plan.kept).enumerate() {
        let was = &old.images[i];
        if im.sha256 != was.content_sha256 {
            bail!("{} is not the image the map was built with (its content changed); remove it with --remove and add the new file under another name", kept_paths[k].display());
        }
        im.intrinsics_source = was.intrinsics_source;
        im.exif_camera = was.exif_camera.clone();
    }
    let first_new = images.len();
    let added = describe_with_progress(&models, &cache, &added_paths, &intrinsics, args.work.quiet)?;
    if !added.unreadable.is_empty() {
        eprintln!("warning: {} unreadable images (corrupt or truncated) not added: {}", added.unreadable.len(), added.unreadable.join(", "));
    }
    images.extend(added.images);
    let from_cache: usize = images[..first_new].iter().map(|im| im.feature_sets_from_cache).sum();
    say(format!("features: {from_cache} of {} feature sets of the map's images from the cache {}", first_new * models.extractors.len(), cache.path().display()));
    clock.done("features");

    let global = mapping::global_descriptors(&mut images, &models, settings.vlad_words, old.codebook.as_ref())?;
    clock.done("global descriptors");
    let pairs = mapping::new_pairs(&mapping::select_pairs(settings.pairs, &images), first_new);
    let spinner = cli::spinner("matching", args.work.quiet);
    spinner.set_message(format!("{} pairs with a new image x {} extractors", pairs.len(), models.extractors.len()));
    let matches = mapping::match_images(&images, &pairs, &models);
    spinner.finish_and_clear();
    clock.done("matching");

    let (start, points_retired) = mapping::kept_model(&old, &plan);
    let (work_dir, _temporary_work) = args.work.work_dir(&out)?;
    let unchanged = || format!("the map could not be updated; {} was not changed", args.bundle.display());
    let mut reconstruction = reconstruct_with_progress(&images, &pairs, &matches, SfmStart::Existing { model: &start, new_poses: new_poses.as_ref() }, false, &work_dir, args.work.quiet).with_context(unchanged)?;
    let untied = mapping::keep_anchored(&mut reconstruction.model, first_new as u32 + 1);
    let not_registered: Vec<String> = (first_new..images.len()).filter(|&i| !reconstruction.model.images.contains_key(&(i as u32 + 1))).map(|i| images[i].name.clone()).collect();
    if first_new < images.len() && not_registered.len() == images.len() - first_new {
        return Err(anyhow::anyhow!(
            "none of the {} new images could be registered into the map ({} were registered by COLMAP only among themselves, sharing fewer than {} points with the map): do they show the same place as the map's images?",
            not_registered.len(),
            untied.len(),
            mapping::MIN_SHARED_POINTS
        ))
        .with_context(unchanged);
    }
    let held = mapping::hold_unchanged(&mut reconstruction.model, &start).with_context(unchanged)?;
    clock.done("COLMAP");

    let points = mapping::attach_points(&reconstruction.model, &images);
    clock.done("labels");
    let mut bundle = mapping::assemble_bundle(images, &reconstruction, points, global, &models, &settings, pairs.len())?;
    bundle.config = shared::bundle::BuildConfig { num_pairs: old.config.num_pairs + pairs.len(), images_folder: old.config.images_folder.clone(), ..old.config.clone() };
    bundle.created_at = old.created_at.clone();
    bundle.lineage = old.lineage.clone();
    let mut step = LineageEntry::now(LineageOperation::Update, Some(parent_sha256.clone()));
    step.images_added = plan.added.iter().filter(|n| !added.unreadable.contains(n)).cloned().collect();
    step.images_folder = args.add.as_ref().map(|d| d.canonicalize().unwrap_or_else(|_| d.clone()));
    step.images_removed = plan.removed.clone();
    bundle.lineage.push(step);
    bundle.write(&out).with_context(|| format!("cannot write the updated bundle {}", out.display()))?;
    clock.done("write bundle");

    // What changed: only with new registered images to ask.
    // The map is written by now: a report that cannot be made is a warning, not a failure.
    let changes = if bundle.images[first_new..].iter().any(|im| im.pose.is_some()) {
        match mapping::scene_changes(&old, &bundle, &mapping::ChangeSettings::default()) {
            Ok(report) => {
                if let Some(dir) = &args.changes {
                    if let Err(e) = crate::changes::write_changes(&report, &old, dir) {
                        eprintln!("warning: the change report could not be written to {}: {e:#}", dir.display());
                    }
                }
                say(crate::changes::summary(&report).trim_end().to_string());
                Some(report)
            }
            Err(e) => {
                eprintln!("warning: cannot tell what changed: {e}");
                None
            }
        }
    } else {
        None
    };
    clock.done("changes");

    let report = UpdateReport {
        bundle: out.clone(),
        parent_sha256,
        images_kept: plan.kept.len(),
        images_added: bundle.lineage.last().map(|s| s.images_added.clone()).unwrap_or_default(),
        images_not_registered: not_registered,
        images_removed: plan.removed.clone(),
        points_retired,
        points_before: old.points.len(),
        points_after: bundle.points.len(),
        held,
        pairs_matched: pairs.len(),
        map_images_paired: pairs.iter().flat_map(|&(i, j)| [i, j]).filter(|&i| i < first_new).collect::<std::collections::BTreeSet<usize>>().len(),
        changed_areas: changes.as_ref().map(|c| c.areas.len()),
        changed_views: changes.as_ref().map(|c| c.changed_views().map(|v| v.name.clone()).collect()).unwrap_or_default(),
        stage_seconds: clock.stages.iter().map(|(n, t)| (n.to_string(), *t)).collect(),
        total_seconds: clock.total_seconds(),
    };
    args.work.write_report(&report)?;
    if !report.images_not_registered.is_empty() {
        eprintln!("warning: {} new images could not be registered (kept unregistered): {}", report.images_not_registered.len(), report.images_not_registered.join(", "));
    }
    say(format!(
        "wrote {}: {} images kept at their poses (largest drift before holding {:.2e}), {} added, {} removed; points {} -> {} ({} retired, {} kept as they were, {} put back after COLMAP dropped them, {} new or extended)",
        out.display(),
        report.images_kept,
        report.held.largest_pose_drift,
        report.images_added.len() - report.images_not_registered.len(),
        report.images_removed.len(),
        report.points_before,
        report.points_after,
        report.points_retired,
        report.held.points_kept,
        report.held.points_restored,
        report.held.points_changed
    ));
    say(format!("stage times: {}", clock.summary()));
    Ok(())
}
