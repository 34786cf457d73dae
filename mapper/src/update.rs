//! `mapper update`: a map changed after a scene change without moving it: new images
//! registered into the existing reconstruction (its poses and cameras fixed), removed
//! images retired with the points only they observed (`shared::mapping::plan_update`,
//! then `shared::mapping::update_map`).

use std::path::PathBuf;

use anyhow::{ensure, Context, Result};
use clap::Args;

use shared::bundle::MapBundle;
use shared::camera::read_intrinsics;
use shared::cli::MappingProgress;
use shared::image::file_name;
use shared::mapping::{self, MappingModels, MappingObserver, StageClock};
use shared::model_runtime::ModelCatalog;

use crate::build::WorkArgs;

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
    let mut clock = StageClock::default();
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
    let (work_dir, _temporary_work) = args.work.work_dir(&out)?;
    clock.done("load models");

    let intrinsics = mapping::update_cameras(&old, &plan, args.intrinsics.as_deref().map(read_intrinsics).transpose()?.unwrap_or_default());
    let request = mapping::UpdateRequest {
        old: &old,
        old_path: &args.bundle,
        parent_sha256,
        plan: &plan,
        kept_paths,
        added_paths,
        added_folder: args.add.as_ref().map(|d| d.canonicalize().unwrap_or_else(|_| d.clone())),
        new_poses,
        models: &models,
        settings,
        intrinsics,
        out,
        cache: &cache,
        work_dir: &work_dir,
        clock,
    };
    let mut progress = MappingProgress::new(args.work.quiet);
    let updated = mapping::update_map(request, &mut progress)?;
    if let Some(changes) = &updated.changes {
        if let Some(dir) = &args.changes {
            if let Err(e) = crate::changes::write_changes(changes, &old, dir) {
                eprintln!("warning: the change report could not be written to {}: {e:#}", dir.display());
            }
        }
        progress.note(crate::changes::summary(changes).trim_end());
    }
    args.work.write_report(&updated.report)
}
