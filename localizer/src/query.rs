//! `localizer query`: query images through the paper's pipeline against one bundle.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::Args;

use shared::camera::{read_intrinsics, Camera};
use shared::geometry::format_pose_line;
use shared::localization::{BadInput, Localized, Localizer, LocalizerConfig, MapIndex, QueryOutputs, QueryReport, Stage};
use shared::model_runtime::ModelCatalog;
use shared::network_cache::NetworkOutputCache;
use shared::bundle::Retrieval;
use shared::profile::Profile;
use shared::localization::QueryPrior;
use shared::retrieval::PositionPrior;

/// The map, the networks and the settings a query runs with (`localizer query` and
/// `localizer serve` alike).
#[derive(Args, Debug)]
pub struct PipelineArgs {
    /// The map bundle built by `mapper build`.
    #[arg(long)]
    map: PathBuf,
    /// `name MODEL width height params...` per query (else EXIF, else a default focal).
    #[arg(long)]
    intrinsics: Option<PathBuf>,
    /// Models directory (else SEMLOC_MODELS); needs the map's extractor models.
    #[arg(long)]
    models: Option<PathBuf>,
    /// Database images retrieved per query.
    #[arg(long)]
    top_k: Option<usize>,
    /// Stages to switch off (comma-separated).
    #[arg(long, value_delimiter = ',')]
    disable: Vec<Stage>,
    /// `standard` (the default), `accurate`, `fast` or `int8`: the extractors a query runs among the map's, and
    /// the networks' settings (docs/speed.md, "Profiles and speed"); --features, --config and --set apply on top.
    #[arg(long, value_enum)]
    profile: Option<Profile>,
    /// Comma-separated local feature extractors to run, each one the map holds (default:
    /// the profile's that the map holds, else the map's own).
    #[arg(long, value_delimiter = ',', value_parser = clap::builder::NonEmptyStringValueParser::new())]
    features: Vec<String>,
    /// TOML file with pipeline thresholds (see LocalizerConfig).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Override one threshold, `name=value` (the LocalizerConfig field names, e.g.
    /// `--set dcv_threshold=2.5 --set scw_alpha2=2`); applied after --config.
    #[arg(long = "set", value_name = "NAME=VALUE")]
    overrides: Vec<String>,
    /// MiB of map images' features (read from the bundle for the images queries retrieve)
    /// kept in memory for the next queries.
    #[arg(long, default_value_t = shared::bundle::DEFAULT_CACHE_BYTES >> 20)]
    map_cache_mib: usize,
    /// Where the queries were taken, `X,Y,R` (horizontal distance) or `X,Y,Z,R`, in the
    /// map's frame and units: retrieval keeps the map images whose camera lies within R.
    /// Without it, on a georeferenced map (`mapper align --geodetic-origin`), each query's
    /// EXIF GPS fix does the same within `gps_prior_radius` metres (`--set
    /// use_exif_gps=false` ignores the fixes).
    #[arg(long, value_name = "X,Y[,Z],R", allow_hyphen_values = true)]
    near: Option<PositionPrior>,
    /// How retrieval searches the map's global descriptors: `exact` (all of them, held in
    /// memory), `codes` (their sign codes shortlist `retrieval_shortlist` images, whose
    /// descriptors are read and ranked; needs a map that stores the codes), or `auto`:
    /// codes for maps of at least 10,000 images (docs/city-scale.md).
    #[arg(long, value_enum, default_value_t = RetrievalArg::Auto)]
    retrieval: RetrievalArg,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum RetrievalArg {
    Auto,
    Exact,
    Codes,
}

impl RetrievalArg {
    fn mode(self) -> Retrieval {
        match self {
            RetrievalArg::Auto => Retrieval::AUTO,
            RetrievalArg::Exact => Retrieval::Exact,
            RetrievalArg::Codes => Retrieval::Codes { min_images: 0 },
        }
    }
}

impl PipelineArgs {
    pub fn map_path(&self) -> &Path {
        &self.map
    }

    /// The prior given on the command line.
    pub fn prior(&self) -> Option<QueryPrior> {
        self.near.map(QueryPrior::given)
    }
}

#[derive(Args, Debug)]
pub struct QueryArgs {
    #[command(flatten)]
    pipeline: PipelineArgs,
    /// A folder of query images, or image files.
    #[arg(long, num_args = 1.., required = true)]
    images: Vec<PathBuf>,
    /// Poses of the localized queries, `name qw qx qy qz tx ty tz` (world-to-camera).
    #[arg(long)]
    out: PathBuf,
    /// Per-query JSON report.
    #[arg(long)]
    report: Option<PathBuf>,
    /// Write pictures here: matches kept (cyan) and rejected by SCC (red) against the best
    /// candidate, and the depth map beside the inliers coloured by DCV.
    #[arg(long)]
    viz: Option<PathBuf>,
    /// Cache of the networks' outputs (features, keypoint labels, depth, global
    /// descriptors), keyed by each query file's content: re-running the same queries with
    /// other settings (--set, --disable, --top-k) then runs no network. Off by default, so
    /// that timings are the networks' own.
    #[arg(long, value_name = "FILE")]
    cache: Option<PathBuf>,
    #[arg(long)]
    quiet: bool,
}

/// The query images: the images of each folder (in name order, named relative to it),
/// and each file given by itself.
fn query_paths(inputs: &[PathBuf]) -> Result<Vec<(String, PathBuf)>> {
    let mut out = Vec::new();
    for p in inputs {
        if p.is_dir() {
            out.extend(shared::image::list_images(p)?.images.into_iter().map(|f| (shared::image::file_name(&f), f)));
        } else if p.is_file() {
            out.push((shared::image::file_name(p), p.clone()));
        } else {
            bail!("query input {} does not exist", p.display());
        }
    }
    if out.is_empty() {
        bail!("no query images in {:?}", inputs);
    }
    Ok(out)
}

/// The settings: the profile's, then the `--config` file, then each `--set NAME=VALUE`,
/// then `--features`.
fn configuration(args: &PipelineArgs) -> Result<LocalizerConfig> {
    let mut config = args.profile.unwrap_or_default().localizer_config();
    if let Some(p) = &args.config {
        config
            .apply_toml(&std::fs::read_to_string(p).with_context(|| format!("cannot read {}", p.display()))?)
            .with_context(|| format!("bad config file {}", p.display()))?;
    }
    config.set(&args.overrides)?;
    if let Some(k) = args.top_k {
        config.top_k = k;
    }
    if !args.features.is_empty() {
        config.extractors = args.features.clone();
    }
    Ok(config)
}

/// The map, its networks and the settings `args` name, loaded ([`Localizer`]), and the
/// queries' intrinsics; the loader's warnings printed.
pub fn load(args: &PipelineArgs, cache: Option<NetworkOutputCache>) -> Result<(Localizer, BTreeMap<String, Camera>)> {
    let disabled: BTreeSet<Stage> = args.disable.iter().copied().collect();
    let config = configuration(args)?;
    let map = MapIndex::open(&args.map, args.retrieval.mode())?;
    if args.retrieval == RetrievalArg::Codes && map.catalog.retrieval_codes.is_none() {
        bail!("--retrieval codes: the map {} stores no retrieval codes (maps built before they existed, or whose global descriptors are not a multiple of 64 long); rebuild it, or use --retrieval exact", args.map.display());
    }
    map.features.set_cache_budget(args.map_cache_mib << 20);
    let held: Vec<&str> = map.catalog.extractors.iter().map(|e| e.name.as_str()).collect();
    if let Some(missing) = args.features.iter().find(|f| !held.contains(&f.as_str())) {
        bail!("--features names {missing}, which the map {} does not hold (it holds {})", args.map.display(), held.join(", "));
    }
    let catalog = ModelCatalog::resolve_dir(args.models.as_deref()).map(|d| ModelCatalog::load(&d)).transpose()?;
    let localizer = Localizer::new(map, catalog.as_ref(), config, disabled, cache).context("the map's models must be available to describe queries the same way (pass --models)")?;
    if let (Some(note), Some(profile)) = (&localizer.models.extractor_note, args.profile) {
        eprintln!("warning: profile {}: {note}", profile.as_str());
    }
    if let Some(warning) = localizer.precision_warning() {
        eprintln!("warning: {warning}");
    }
    let intrinsics = args.intrinsics.as_deref().map(read_intrinsics).transpose()?.unwrap_or_default();
    Ok((localizer, intrinsics))
}

pub fn run(args: QueryArgs) -> Result<()> {
    let cache = args.cache.as_deref().map(NetworkOutputCache::open).transpose()?;
    let (localizer, intrinsics) = load(&args.pipeline, cache)?;
    let queries = query_paths(&args.images)?;
    let outputs = QueryOutputs { pictures: args.viz.as_deref(), keep_matches: false };
    let bar = shared::cli::bar(queries.len(), "localizing", args.quiet);
    let (mut lines, mut reports, mut bad_input) = (String::new(), Vec::new(), Vec::new());
    for (name, path) in &queries {
        bar.set_message(name.clone());
        match localizer.localize_file(name, path, &intrinsics, args.pipeline.prior().as_ref(), outputs)? {
            Ok(Localized { report, pose, notes, .. }) => {
                for note in notes {
                    bar.suspend(|| eprintln!("{note}"));
                }
                if let Some(why) = &report.failure {
                    bar.suspend(|| eprintln!("{name}: not localized: {why}"));
                }
                if let Some(p) = pose {
                    lines += &format_pose_line(name, &p);
                    lines.push('\n');
                }
                reports.push(report);
            }
            Err(BadInput(why)) => {
                bar.suspend(|| eprintln!("warning: {name}: not localized: {why}"));
                reports.push(QueryReport { name: name.clone(), failure: Some(why), ..Default::default() });
                bad_input.push(name.clone());
            }
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    shared::files::write_atomically(&args.out, lines.as_bytes())?;
    if let Some(r) = &args.report {
        shared::files::write_atomically(r, serde_json::to_string_pretty(&reports)?.as_bytes())?;
    }
    let ok = reports.iter().filter(|r| r.localized).count();
    if !args.quiet {
        eprintln!("localized {ok} of {} queries; poses in {}", reports.len(), args.out.display());
    }
    if !bad_input.is_empty() {
        bail!("{} of {} queries could not be tried (unreadable image, or intrinsics that do not fit it): {}; the others' poses are in {}", bad_input.len(), reports.len(), bad_input.join(", "), args.out.display());
    }
    Ok(())
}
