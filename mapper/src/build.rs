//! `mapper build`: the mapping pipeline of `shared::mapping`, with progress and a report.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::builder::NonEmptyStringValueParser;
use clap::Args;

use shared::camera::read_intrinsics;
use shared::geometry::Pose;
use shared::image::file_name;
use shared::features::ExtractionConfig;
use shared::mapping::{self, KnownPoses, MapSettings, MappingModels, MappingObserver, PairSelection, StageClock};
use shared::model_runtime::ModelCatalog;
use shared::network_cache::NetworkOutputCache;
use shared::profile::Profile;
use shared::cli::{self, MappingProgress};
use shared::sfm::SfmMethod;

#[derive(Args, Debug)]
pub struct BuildArgs {
    /// Folder of database images (JPEG, PNG, TIFF); other files are skipped and listed.
    #[arg(long)]
    images: PathBuf,
    /// The bundle to write (SQLite). Replaced only when the new one is complete.
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    networks: NetworkArgs,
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
    /// How the poses are found when they are not given: `incremental` (COLMAP's
    /// incremental mapper), `global` (GLOMAP: rotation averaging, then global positioning)
    /// or `hierarchical` (overlapping clusters reconstructed incrementally, then merged).
    #[arg(long, value_enum, default_value = "incremental", conflicts_with_all = ["poses", "from_colmap"])]
    sfm: SfmMethod,
    #[command(flatten)]
    pairs: PairArgs,
    #[command(flatten)]
    work: WorkArgs,
}

/// The networks of a map and their settings, for `build` and for the `describe` and
/// `match` tasks of a distributed build (which must see the same).
#[derive(Args, Debug)]
pub struct NetworkArgs {
    /// Models directory with models.toml (else SEMLOC_MODELS; else the model-free `classic` extractor only).
    #[arg(long)]
    models: Option<PathBuf>,
    /// Comma-separated local feature extractors (default: the profile's; `classic` without a models directory).
    #[arg(long, value_delimiter = ',', value_parser = NonEmptyStringValueParser::new())]
    features: Vec<String>,
    #[command(flatten)]
    extraction: cli::ExtractionArgs,
    /// `standard` (ALIKED, the default), `accurate` (R2D2 and DISK), `fast` (XFeat) or
    /// `int8` (R2D2 and DISK in their INT8 variants, a shorter R2D2 pyramid): the
    /// extractors (unless --features names them) and the networks' settings
    /// (docs/speed.md, "Profiles and speed"). A map serves the queries of every profile whose extractors it holds.
    #[arg(long, value_enum, default_value = "standard")]
    profile: Profile,
    /// Refine the keypoints of the map's tracks on R2D2's and DISK's descriptor maps
    /// (featuremetric) and triangulate the points again from them. Needs known poses
    /// (--poses or --from-colmap); docs/accuracy.md, "Featuremetric refinement of the map's keypoints".
    #[arg(long)]
    pub featuremetric: bool,
}

impl NetworkArgs {
    /// The extraction settings and the networks, loaded (a missing precision variant is
    /// warned of: float32 runs instead).
    pub fn load(&self) -> Result<(ExtractionConfig, MappingModels)> {
        let catalog = ModelCatalog::resolve_dir(self.models.as_deref()).map(|d| ModelCatalog::load(&d)).transpose()?;
        let names = self.profile.extractor_names(&self.features, catalog.as_ref())?;
        // The track keypoints are refined on the descriptor maps around them.
        let extraction = ExtractionConfig { descriptor_patches: self.featuremetric, ..self.extraction.apply(self.profile.extraction()) };
        let models = MappingModels::load(catalog.as_ref(), &names, &extraction)?;
        let precision = extraction.precision;
        let missing = shared::bundle::ModelRecord::without_variant(&models.records, precision);
        if !missing.is_empty() {
            eprintln!("warning: the models directory has no {} variant of {}: float32 runs instead (scripts/quantize_models.py writes variants)", precision.as_str(), missing.join(", "));
        }
        Ok((extraction, models))
    }
}

/// Which image pairs are matched, for `build` and the `match` tasks.
#[derive(Args, Debug)]
pub struct PairArgs {
    /// `exhaustive`, `retrieval:K` (the K most similar by global descriptor), `poses:K`
    /// (the K nearest cameras looking the same way; known poses only) or `auto`:
    /// exhaustive up to 40 images, else 20 per image by pose at known poses and by
    /// retrieval otherwise.
    #[arg(long, default_value = "auto")]
    pub pairs: PairSelection,
    /// Words of the VLAD codebook (when no global descriptor model is configured).
    #[arg(long, default_value_t = 64)]
    pub vlad_words: usize,
}

impl PairArgs {
    /// The global descriptor of every image (stage 3) and the pairs they, or the known
    /// `poses`, choose (stage 4).
    pub fn select(&self, images: &mut [mapping::DescribedImage], models: &MappingModels, poses: Option<&BTreeMap<String, Pose>>) -> Result<(mapping::GlobalDescriptors, Vec<(usize, usize)>)> {
        Ok(mapping::global_descriptors_and_pairs(images, models, self.pairs, self.vlad_words, poses)?)
    }
}

/// Where a mapping run keeps its work and what it says, for `build` and `update`.
#[derive(Args, Debug)]
pub struct WorkArgs {
    /// Cache of the networks' outputs (default: .semloc-cache/network_outputs.sqlite beside the bundle).
    #[arg(long)]
    pub cache: Option<PathBuf>,
    /// Keep COLMAP's work folder (database.db, model) here instead of deleting it.
    #[arg(long)]
    pub keep_work: Option<PathBuf>,
    /// Write a JSON summary of the run (seconds per stage, counts) here.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// No progress bars or summary (warnings about left-out input are still printed).
    #[arg(long)]
    pub quiet: bool,
}

impl WorkArgs {
    /// The network output cache: --cache, else beside the bundle `out`.
    pub fn open_cache(&self, out: &Path) -> Result<NetworkOutputCache> {
        Ok(NetworkOutputCache::open(&self.cache.clone().unwrap_or_else(|| folder_of(out).join(".semloc-cache/network_outputs.sqlite")))?)
    }

    /// COLMAP's work folder for writing `out`: --keep-work, else a temporary folder beside
    /// `out` (removed when the returned guard is dropped).
    pub fn work_dir(&self, out: &Path) -> Result<(PathBuf, Option<tempfile::TempDir>)> {
        if let Some(dir) = &self.keep_work {
            return Ok((dir.clone(), None));
        }
        let dir = folder_of(out);
        let temporary = tempfile::Builder::new().prefix(&format!(".{}.work-", file_name(out))).tempdir_in(&dir).with_context(|| format!("cannot create a work folder in {}", dir.display()))?;
        Ok((temporary.path().to_path_buf(), Some(temporary)))
    }

    /// Writes the run's JSON report when --report asks for it.
    pub fn write_report(&self, report: &impl serde::Serialize) -> Result<()> {
        if let Some(path) = &self.report {
            shared::files::write_atomically(path, serde_json::to_string_pretty(report)?.as_bytes()).with_context(|| format!("cannot write the report {}", path.display()))?;
        }
        Ok(())
    }
}

/// The folder a file is written into.
fn folder_of(path: &Path) -> PathBuf {
    path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new(".")).to_path_buf()
}

pub fn run(args: BuildArgs) -> Result<()> {
    let mut clock = StageClock::default();
    let mut progress = MappingProgress::new(args.work.quiet);
    let mut folder = shared::image::list_images(&args.images)?;
    if !folder.other_files.is_empty() {
        let names: Vec<String> = folder.other_files.iter().map(|p| file_name(p)).collect();
        progress.note(&format!("skipping {} files that are not images: {}", names.len(), names.join(", ")));
    }
    let reference_model = args.from_colmap.as_deref().map(|dir| reference_model(dir, &args.images, &mut folder.images)).transpose()?;
    if args.networks.featuremetric && args.poses.is_none() && args.from_colmap.is_none() {
        bail!("--featuremetric refines the keypoints of a map at known poses: give them with --poses or --from-colmap, or build without --featuremetric");
    }
    let (extraction, models) = args.networks.load()?;
    let settings = MapSettings { images_folder: args.images.clone(), extraction, pairs: args.pairs.pairs, vlad_words: args.pairs.vlad_words, featuremetric_keypoints: args.networks.featuremetric };
    let (intrinsics, known_poses) = match reference_model {
        Some((intrinsics, poses)) => (intrinsics, Some(poses)),
        None => (
            args.intrinsics.as_deref().map(read_intrinsics).transpose()?.unwrap_or_default(),
            args.poses.as_ref().map(|p| shared::geometry::read_poses(p).map(|poses| KnownPoses { file: p.clone(), poses })).transpose()?,
        ),
    };
    let cache = args.work.open_cache(&args.out)?;
    let (work_dir, _temporary_work) = args.work.work_dir(&args.out)?;
    clock.done("load models");
    let request = mapping::BuildRequest {
        images: folder.images,
        out: args.out.clone(),
        models: &models,
        settings,
        intrinsics,
        known_poses,
        sfm: args.sfm,
        refine_intrinsics: args.refine_intrinsics,
        cache: &cache,
        work_dir: &work_dir,
        clock,
    };
    let (_, report) = mapping::build_map(request, &mut progress)?;
    args.work.write_report(&report)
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
