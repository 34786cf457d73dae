//! `mapper update`: a map changed after a scene change without moving it: new images
//! registered into the existing reconstruction (its poses and cameras fixed), removed
//! images retired with the points only they observed (`shared::mapping::plan_update`,
//! `kept_model`, `settle_registration`, `updated_bundle`).

use std::path::{Path, PathBuf};

use anyhow::{ensure, Context, Result};
use clap::Args;

use shared::bundle::MapBundle;
use shared::camera::read_intrinsics;
use shared::cli;
use shared::image::file_name;
use shared::mapping::{self, MappingModels, SfmStart, UpdateReport, UpdateStep};
use shared::model_runtime::ModelCatalog;

use crate::build::{describe_with_progress, match_with_progress, reconstruct_with_progress, WorkArgs};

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
            let images = shared::image::list_images(dir)?.images;
            ensure!(!images.is_empty(), "{} holds no images to add", dir.display());
            images
        }
        None => Vec::new(),
    };
    let added_names: Vec<String> = added_paths.iter().map(|p| file_name(p)).collect();
    ensure!(args.poses.is_none() || args.add.is_some(), "--poses gives the poses of new images: pass them with --add");
    let new_poses = args.poses.as_deref().map(|file| mapping::poses_of_new_images(file, &added_names)).transpose()?;
    let plan = mapping::plan_update(&old, &remove, &added_names).with_context(|| format!("cannot update {}; it was not changed", args.bundle.display()))?;
    let kept_paths = mapping::kept_image_paths(&old, &plan, args.map_images.as_deref())?;

    let catalog = ModelCatalog::resolve_dir(args.models.as_deref()).map(|d| ModelCatalog::load(&d)).transpose()?;
    let settings = mapping::update_settings(&old)?;
    let models = MappingModels::load(catalog.as_ref(), &old.config.extractors, &settings.extraction)?;
    mapping::check_same_models(&old, &models)?;
    let out = args.out.clone().unwrap_or_else(|| args.bundle.clone());
    let cache = args.work.open_cache(&out)?;
    clock.done("load models");

    let intrinsics = mapping::update_cameras(&old, &plan, args.intrinsics.as_deref().map(read_intrinsics).transpose()?.unwrap_or_default());
    say(format!("updating {}: {} images kept, {} removed, {} to add, with {models}", args.bundle.display(), plan.kept.len(), plan.removed.len(), plan.added.len()));
    let kept = describe_with_progress(&models, &cache, &kept_paths, &intrinsics, args.work.quiet)?;
    ensure!(kept.unreadable.is_empty(), "map images that are no longer readable: {} (remove them with --remove)", kept.unreadable.join(", "));
    let mut images = kept.images;
    mapping::carry_over_kept(&old, &plan, &mut images, &kept_paths)?;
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
    let matches = match_with_progress(&images, &pairs, &models, &cache, args.work.quiet)?.matches;
    clock.done("matching");

    let (start, points_retired) = mapping::kept_model(&old, &plan);
    let (work_dir, _temporary_work) = args.work.work_dir(&out)?;
    let unchanged = || format!("the map could not be updated; {} was not changed", args.bundle.display());
    let sfm_start = SfmStart::Existing { model: &start, new_poses: new_poses.as_ref() };
    let mut reconstruction = reconstruct_with_progress(&images, &pairs, &matches, sfm_start, false, &work_dir, args.work.quiet).with_context(unchanged)?;
    let registration = mapping::settle_registration(&mut reconstruction, &start, &images, first_new).with_context(unchanged)?;
    clock.done("COLMAP");

    let points = mapping::attach_points(&reconstruction.model, &images);
    clock.done("labels");
    let step = UpdateStep { parent_sha256: &parent_sha256, images_folder: args.add.as_ref().map(|d| d.canonicalize().unwrap_or_else(|_| d.clone())), unreadable: &added.unreadable };
    let bundle = mapping::updated_bundle(&old, &plan, images, &reconstruction, points, global, &models, &settings, pairs.len(), step)?;
    bundle.write(&out).with_context(|| format!("cannot write the updated bundle {}", out.display()))?;
    clock.done("write bundle");
    let changes = report_changes(&old, &bundle, first_new, args.changes.as_deref(), args.work.quiet);
    clock.done("changes");

    let report = UpdateReport::new(&out, &old, &bundle, &plan, points_retired, registration, &pairs, first_new, changes.as_ref(), &clock.stages, clock.total_seconds());
    args.work.write_report(&report)?;
    if !report.images_not_registered.is_empty() {
        eprintln!("warning: {} new images could not be registered (kept unregistered): {}", report.images_not_registered.len(), report.images_not_registered.join(", "));
    }
    say(report.to_string());
    say(format!("stage times: {}", clock.summary()));
    Ok(())
}

/// What changed (`mapper changes`), written to `dir` when given; only when new images
/// were registered to ask. The map is written by now: a report that cannot be made is a
/// warning, not a failure.
fn report_changes(old: &MapBundle, bundle: &MapBundle, first_new: usize, dir: Option<&Path>, quiet: bool) -> Option<mapping::ChangeReport> {
    if !bundle.images[first_new..].iter().any(|im| im.pose.is_some()) {
        return None;
    }
    match mapping::scene_changes(old, bundle, &mapping::ChangeSettings::default()) {
        Ok(report) => {
            if let Some(dir) = dir {
                if let Err(e) = crate::changes::write_changes(&report, old, dir) {
                    eprintln!("warning: the change report could not be written to {}: {e:#}", dir.display());
                }
            }
            if !quiet {
                eprintln!("{}", crate::changes::summary(&report).trim_end());
            }
            Some(report)
        }
        Err(e) => {
            eprintln!("warning: cannot tell what changed: {e}");
            None
        }
    }
}
