//! `mapper build`: the mapping pipeline of `shared::mapping`, with progress and a report.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::builder::NonEmptyStringValueParser;
use clap::Args;

use shared::camera::read_intrinsics;
use shared::features::default_extractor_names;
use shared::image::file_name;
use shared::mapping::{self, KnownPoses, MapSettings, MappingModels, PairSelection};
use shared::model_runtime::ModelCatalog;
use shared::network_cache::NetworkOutputCache;
use shared::profile::Profile;
use shared::cli;
use shared::sfm::HELPER_LINE_PREFIX;

#[derive(Args, Debug)]
pub struct BuildArgs {
    /// Folder of database images (JPEG, PNG, TIFF); other files are skipped and listed.
    #[arg(long)]
    images: PathBuf,
    /// The bundle to write (SQLite). Replaced only when the new one is complete.
    #[arg(long)]
    out: PathBuf,
    /// Models directory with models.toml (else SEMLOC_MODELS; else the model-free `classic` extractor only).
    #[arg(long)]
    models: Option<PathBuf>,
    /// Comma-separated local feature extractors (default: every local-feature model, else `classic`).
    #[arg(long, value_delimiter = ',', value_parser = NonEmptyStringValueParser::new())]
    features: Vec<String>,
    /// `name MODEL width height params...` per image (COLMAP camera models), used as given.
    #[arg(long)]
    intrinsics: Option<PathBuf>,
    /// Let SfM refine the focal and distortion of cameras given with --intrinsics too.
    #[arg(long)]
    refine_intrinsics: bool,
    /// `name qw qx qy qz tx ty tz` per image (world-to-camera): triangulate at these fixed poses instead of SfM.
    #[arg(long)]
    poses: Option<PathBuf>,
    /// An existing COLMAP model (binary or text) of these images: its cameras and poses are
    /// used as given and the points triangulated at them with this toolkit's features;
    /// images of --images that the model does not have are left out and listed.
    #[arg(long, conflicts_with_all = ["poses", "intrinsics", "refine_intrinsics"])]
    from_colmap: Option<PathBuf>,
    /// `exhaustive`, `retrieval:K` or `auto` (exhaustive up to 40 images).
    #[arg(long, default_value = "auto")]
    pairs: PairSelection,
    #[command(flatten)]
    extraction: cli::ExtractionArgs,
    /// `accurate` (float networks, R2D2's full pyramid) or `fast` (the INT8 variants of
    /// the models directory, a pyramid of levels 2^(1/2) apart). Queries of either
    /// profile run against maps of either.
    #[arg(long, value_enum, default_value = "accurate")]
    profile: Profile,
    /// Words of the VLAD codebook (when no global descriptor model is configured).
    #[arg(long, default_value_t = 64)]
    vlad_words: usize,
    /// Cache of the networks' outputs (default: .semloc-cache/network_outputs.sqlite beside the bundle).
    #[arg(long)]
    cache: Option<PathBuf>,
    /// Keep COLMAP's work folder (database.db, model) here instead of deleting it.
    #[arg(long)]
    keep_work: Option<PathBuf>,
    /// Write a JSON summary of the build (seconds per stage, counts) here.
    #[arg(long)]
    report: Option<PathBuf>,
    /// No progress bars or summary (warnings about left-out input are still printed).
    #[arg(long)]
    quiet: bool,
}

pub fn run(args: BuildArgs) -> Result<()> {
    let mut clock = cli::StageClock::default();
    let say = |msg: String| if !args.quiet { eprintln!("{msg}") };
    let mut folder = shared::image::list_images(&args.images)?;
    if !folder.other_files.is_empty() {
        let names: Vec<String> = folder.other_files.iter().map(|p| file_name(p)).collect();
        say(format!("skipping {} files that are not images: {}", names.len(), names.join(", ")));
    }
    let reference_model = args.from_colmap.as_deref().map(|dir| reference_model(dir, &args.images, &mut folder.images)).transpose()?;
    if folder.images.len() < 2 {
        bail!("{} holds {} images; a map needs at least 2", args.images.display(), folder.images.len());
    }
    let catalog = ModelCatalog::resolve_dir(args.models.as_deref()).map(|d| ModelCatalog::load(&d)).transpose()?;
    let names = if args.features.is_empty() { default_extractor_names(catalog.as_ref()) } else { args.features.clone() };
    let settings = MapSettings { images_folder: args.images.clone(), extraction: args.profile.extraction((&args.extraction).into()), pairs: args.pairs, vlad_words: args.vlad_words };
    let models = MappingModels::load(catalog.as_ref(), &names, &settings.extraction)?;
    let precision = settings.extraction.precision;
    let missing = shared::bundle::ModelRecord::without_variant(&models.records, precision);
    if !missing.is_empty() {
        eprintln!("warning: the models directory has no {} variant of {}: float32 runs instead (scripts/quantize_models.py writes variants)", precision.as_str(), missing.join(", "));
    }
    let (intrinsics, known_poses) = match reference_model {
        Some((intrinsics, poses)) => (intrinsics, Some(poses)),
        None => (
            args.intrinsics.as_deref().map(read_intrinsics).transpose()?.unwrap_or_default(),
            args.poses.as_ref().map(|p| shared::geometry::read_poses(p).map(|poses| KnownPoses { file: p.clone(), poses })).transpose()?,
        ),
    };
    let out_dir = args.out.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let cache = NetworkOutputCache::open(&args.cache.clone().unwrap_or_else(|| out_dir.join(".semloc-cache/network_outputs.sqlite")))?;
    say(format!("mapping {} images with {models}", folder.images.len()));
    clock.done("load models");

    let bar = cli::bar(folder.images.len(), "features", args.quiet);
    let mut on_image = |path: &Path, unreadable: Option<&shared::Error>| {
        // Lost input is said even with --quiet.
        if let Some(e) = unreadable {
            bar.suspend(|| eprintln!("warning: left out of the map: {e}"));
        }
        bar.set_message(file_name(path));
        bar.inc(1);
    };
    let mut described = mapping::describe_images(&models, &cache, &folder.images, &intrinsics, &mut on_image)?;
    bar.finish_and_clear();
    let unreadable = std::mem::take(&mut described.unreadable);
    if !unreadable.is_empty() {
        eprintln!("warning: {} unreadable images (corrupt or truncated) left out of the map: {}", unreadable.len(), unreadable.join(", "));
    }
    let n = described.images.len();
    if n < 2 {
        bail!("only {n} readable images remain in {}; a map needs at least 2", args.images.display());
    }
    let (keypoints, from_cache, sets) = (described.keypoints(), described.feature_sets_from_cache(), n * models.extractors.len());
    say(format!("features: {keypoints} keypoints over {n} images ({from_cache} of {sets} feature sets from the cache {})", cache.path().display()));
    clock.done("features");

    let mut images = described.images;
    let global = mapping::global_descriptors(&mut images, &models, settings.vlad_words)?;
    clock.done("global descriptors");
    let pairs = mapping::select_pairs(settings.pairs, &images);
    let spinner = cli::spinner("matching", args.quiet);
    spinner.set_message(format!("{} pairs x {} extractors", pairs.len(), models.extractors.len()));
    let matches = mapping::match_images(&images, &pairs);
    spinner.finish_and_clear();
    clock.done("matching");

    let temporary_work = tempfile::Builder::new().prefix(&format!(".{}.work-", file_name(&args.out))).tempdir_in(out_dir).with_context(|| format!("cannot create a work folder in {}", out_dir.display()))?;
    let work_dir = args.keep_work.as_deref().unwrap_or(temporary_work.path());
    let spinner = cli::spinner("COLMAP", args.quiet);
    let mut on_line = |line: &str| match line.strip_prefix(HELPER_LINE_PREFIX) {
        Some(msg) if msg.starts_with("warning:") => spinner.suspend(|| eprintln!("COLMAP {msg}")),
        Some(msg) if spinner.is_hidden() => say(format!("COLMAP: {msg}")),
        Some(msg) => spinner.set_message(msg.to_string()),
        None => {}
    };
    let reconstruction = mapping::reconstruct(&images, &pairs, &matches, known_poses.as_ref(), args.refine_intrinsics, work_dir, &mut on_line);
    spinner.finish_and_clear();
    let reconstruction = reconstruction.context("structure from motion failed; no bundle was written")?;
    clock.done("COLMAP");

    let points = mapping::attach_points(&reconstruction.model, &images);
    clock.done("labels");
    let bundle = mapping::assemble_bundle(images, &reconstruction, points, global, &models, &settings, pairs.len())?;
    bundle.write(&args.out).with_context(|| format!("cannot write the bundle {}", args.out.display()))?;
    clock.done("write bundle");

    let report = mapping::BuildReport::new(&args.out, &bundle, &reconstruction, unreadable, &clock.stages, clock.total_seconds());
    if let Some(path) = &args.report {
        shared::files::write_atomically(path, serde_json::to_string_pretty(&report)?.as_bytes()).with_context(|| format!("cannot write the build report {}", path.display()))?;
    }
    say(report.to_string());
    say(format!("stage times: {}", clock.summary()));
    Ok(())
}

/// The cameras (by image name) and poses of an existing COLMAP model, used as given;
/// `images` keeps only the images the model has. What the folder and the model do not
/// share is said.
fn reference_model(dir: &Path, folder: &Path, images: &mut Vec<PathBuf>) -> Result<(std::collections::BTreeMap<String, shared::camera::Camera>, KnownPoses)> {
    let model = shared::colmap::read_model(dir).with_context(|| format!("cannot read the COLMAP model given with --from-colmap {}", dir.display()))?;
    let mut intrinsics = std::collections::BTreeMap::new();
    let mut poses = std::collections::BTreeMap::new();
    for im in model.images.values() {
        // `validate` checked that every image's camera exists.
        if let Some(camera) = model.cameras.get(&im.camera_id) {
            intrinsics.insert(im.name.clone(), camera.clone());
            poses.insert(im.name.clone(), im.pose);
        }
    }
    let (kept, left_out): (Vec<PathBuf>, Vec<PathBuf>) = std::mem::take(images).into_iter().partition(|p| poses.contains_key(&file_name(p)));
    if !left_out.is_empty() {
        let names: Vec<String> = left_out.iter().map(|p| file_name(p)).collect();
        eprintln!("warning: {} images of {} are not in the COLMAP model {} and are left out of the map: {}", names.len(), folder.display(), dir.display(), names.join(", "));
    }
    let in_folder: std::collections::BTreeSet<String> = kept.iter().map(|p| file_name(p)).collect();
    let missing: Vec<&String> = poses.keys().filter(|n| !in_folder.contains(*n)).collect();
    if !missing.is_empty() {
        let names: Vec<&str> = missing.iter().map(|n| n.as_str()).collect();
        eprintln!("warning: {} images of the COLMAP model are not in {}: {}", names.len(), folder.display(), names.join(", "));
    }
    *images = kept;
    Ok((intrinsics, KnownPoses { file: dir.to_path_buf(), poses }))
}
