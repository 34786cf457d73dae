//! `localizer query`: query images through the paper's pipeline against one bundle.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::Args;

use shared::camera::{read_intrinsics, IntrinsicsSource};
use shared::geometry::format_pose_line;
use shared::localization::rules::SccVerdict;
use shared::localization::{localize, query_camera, LocalizerConfig, MapIndex, QueryDetails, QueryImage, QueryModels, QueryReport, Stage};
use shared::model_runtime::{sha256_hex, ModelCatalog};
use shared::network_cache::NetworkOutputCache;
use shared::profile::Profile;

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
}

impl PipelineArgs {
    pub fn map_path(&self) -> &Path {
        &self.map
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

/// At most this many match lines per picture, evenly sampled, so that a person can read it.
const VIZ_MAX_LINES: usize = 150;

/// What the SCC picture shows (Fig. 2): the query's matches against its best candidate,
/// kept (cyan), kept by the map's calibration where the paper's plain rules would remove
/// them (yellow) and removed (red).
#[derive(Clone, Debug)]
pub struct SccMatches {
    /// The candidate: its name in the map and where its image file is.
    pub database_name: String,
    pub database_path: PathBuf,
    pub lines: Vec<shared::viz::MatchLine>,
}

impl SccMatches {
    /// The lines to draw of a query's best candidate; `None` when no candidate was kept.
    pub fn of(map: &MapIndex, details: &QueryDetails) -> Result<Option<SccMatches>> {
        use shared::viz::{CYAN, RED, YELLOW};
        let Some(best) = details.best_candidate else { return Ok(None) };
        let db_features = map.features.image(best)?;
        let step = (details.best_matches.len() / VIZ_MAX_LINES).max(1);
        let lines = details
            .best_matches
            .iter()
            .step_by(step)
            .map(|&(qk, dk, x, verdict)| {
                let q = details.features[x].keypoints[qk];
                let d = db_features.features[details.map_extractors[x]].features.keypoints[dk];
                let colour = match verdict {
                    SccVerdict::Keep => CYAN,
                    SccVerdict::KeptByMap => YELLOW,
                    SccVerdict::Dynamic | SccVerdict::LabelMismatch => RED,
                };
                ((q.x, q.y), (d.x, d.y), colour)
            })
            .collect();
        let database_name = map.catalog.images[best].name.clone();
        let database_path = map.catalog.image_paths().remove(&database_name).unwrap_or_else(|| map.catalog.config.images_folder.join(&database_name));
        Ok(Some(SccMatches { database_name, database_path, lines }))
    }

    /// The picture: the query beside the candidate, read from the map's images folder.
    pub fn figure(&self, query: &image::RgbImage) -> Result<image::RgbImage> {
        let db_image = shared::image::load_rgb(&self.database_path).with_context(|| format!("the map's image {} is not readable", self.database_path.display()))?;
        Ok(shared::viz::matches_figure(query, &db_image, &self.lines, 480))
    }
}

fn write_viz(dir: &Path, name: &str, query: &image::RgbImage, details: &QueryDetails, matches: Option<&SccMatches>) -> Result<()> {
    use shared::viz::{depth_figure, CYAN, RED};
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let stem = Path::new(name).file_stem().map(|s| s.to_string_lossy().replace('/', "_")).unwrap_or_default();
    if let Some(matches) = matches {
        matches.figure(query)?.save(dir.join(format!("{stem}_scc.png")))?;
    }
    if let Some(depth) = &details.depth {
        let points: Vec<_> = details.dcv.iter().map(|(c, _, ok)| ((c.pixel.0 as f32, c.pixel.1 as f32), if *ok { CYAN } else { RED })).collect();
        depth_figure(query, depth, &points, 480).save(dir.join(format!("{stem}_dcv.png")))?;
    }
    Ok(())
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

/// Everything a query runs with, loaded once.
pub struct Pipeline {
    pub map: MapIndex,
    pub models: QueryModels,
    pub config: LocalizerConfig,
    pub disabled: BTreeSet<Stage>,
    pub intrinsics: BTreeMap<String, shared::camera::Camera>,
}

impl Pipeline {
    pub fn load(args: &PipelineArgs, cache: Option<NetworkOutputCache>) -> Result<Pipeline> {
        let disabled: BTreeSet<Stage> = args.disable.iter().copied().collect();
        let config = configuration(args)?;
        let map = MapIndex::open(&args.map)?;
        map.features.set_cache_budget(args.map_cache_mib << 20);
        let held: Vec<&str> = map.catalog.extractors.iter().map(|e| e.name.as_str()).collect();
        if let Some(missing) = args.features.iter().find(|f| !held.contains(&f.as_str())) {
            bail!("--features names {missing}, which the map {} does not hold (it holds {})", args.map.display(), held.join(", "));
        }
        let catalog = ModelCatalog::resolve_dir(args.models.as_deref()).map(|d| ModelCatalog::load(&d)).transpose()?;
        let models = QueryModels::for_map(&map.catalog, catalog.as_ref(), &config, !disabled.contains(&Stage::Dcv), cache)
            .context("the map's models must be available to describe queries the same way (pass --models)")?;
        if let (Some(note), Some(profile)) = (&models.extractor_note, args.profile) {
            eprintln!("warning: profile {}: {note}", profile.as_str());
        }
        let missing = models.missing_variants(config.network_precision);
        if !missing.is_empty() {
            eprintln!(
                "warning: the models directory has no {} variant of {}: {} run in {} (scripts/quantize_models.py writes variants)",
                config.network_precision.as_str(),
                missing.join(", "),
                if missing.len() == 1 { "it" } else { "they" },
                models.records.iter().find(|r| missing.contains(&r.name)).map_or("float32", |r| r.precision.as_str())
            );
        }
        let intrinsics = args.intrinsics.as_deref().map(read_intrinsics).transpose()?.unwrap_or_default();
        Ok(Pipeline { map, models, config, disabled, intrinsics })
    }

    /// A run of this pipeline, with `intrinsics` for the queries' cameras.
    pub fn run<'a>(&'a self, intrinsics: &'a BTreeMap<String, shared::camera::Camera>, viz: Option<&'a Path>) -> QueryRun<'a> {
        QueryRun { map: &self.map, models: &self.models, config: &self.config, disabled: &self.disabled, intrinsics, viz, keep_matches: false }
    }
}

/// What a query run needs besides the query.
pub struct QueryRun<'a> {
    map: &'a MapIndex,
    models: &'a QueryModels,
    config: &'a LocalizerConfig,
    disabled: &'a BTreeSet<Stage>,
    intrinsics: &'a BTreeMap<String, shared::camera::Camera>,
    viz: Option<&'a Path>,
    /// Hand back the SCC picture's lines with each answer ([`Localized::matches`]).
    pub keep_matches: bool,
}

/// One query's outcome.
pub struct Localized {
    pub report: QueryReport,
    pub pose: Option<shared::geometry::Pose>,
    /// The SCC picture's lines, when asked for and a candidate was kept.
    pub matches: Option<SccMatches>,
}

/// A query that could not even be tried: its file is not a whole image, or its
/// intrinsics do not fit it. Said even with --quiet; the command fails once the other
/// queries are done.
pub struct BadInput(pub String);

impl QueryRun<'_> {
    /// Localizes one query file. An error is a failure of the machinery (a network, the
    /// cache), which ends the command.
    pub fn localize_file(&self, name: &str, path: &Path, bar: &indicatif::ProgressBar) -> Result<std::result::Result<Localized, BadInput>> {
        let decode_started = std::time::Instant::now();
        let read = std::fs::read(path).map_err(|e| e.to_string()).and_then(|bytes| Ok((shared::image::decode_rgb(&bytes)?, bytes)));
        let decode_ms = decode_started.elapsed().as_secs_f64() * 1e3;
        let (image, bytes) = match read {
            Ok(read) => read,
            Err(why) => return Ok(Err(BadInput(format!("cannot read image {}: {why}", path.display())))),
        };
        let (camera, source) = match query_camera(&self.map.catalog, name, path, image.width(), image.height(), self.intrinsics) {
            Ok(c) => c,
            Err(e) => return Ok(Err(BadInput(e.to_string()))),
        };
        // The cache key is the file's content, as the mapper's.
        let sha256 = self.models.cache.is_some().then(|| sha256_hex(&bytes));
        let query = QueryImage { name, image: &image, sha256 };
        let (mut report, pose, details) = localize(self.map, self.models, self.config, self.disabled, &query, &camera, matches!(source, IntrinsicsSource::File | IntrinsicsSource::Map))
            .with_context(|| format!("cannot localize {}", path.display()))?;
        report.timings_ms.insert("decode".into(), decode_ms);
        // Decode to pose, without the pictures of --viz.
        report.timings_ms.insert("total".into(), decode_started.elapsed().as_secs_f64() * 1e3);
        let mut matches = None;
        if self.viz.is_some() || self.keep_matches {
            match SccMatches::of(self.map, &details) {
                Ok(m) => matches = m,
                Err(e) => bar.suspend(|| eprintln!("{name}: no matches picture: {e:#}")),
            }
        }
        if let Some(dir) = self.viz {
            if let Err(e) = write_viz(dir, name, &image, &details, matches.as_ref()) {
                bar.suspend(|| eprintln!("{name}: no pictures: {e:#}"));
            }
        }
        if report.focal_source.is_empty() {
            report.focal_source = source.name().to_string();
        }
        Ok(Ok(Localized { report, pose, matches: matches.filter(|_| self.keep_matches) }))
    }
}

pub fn run(args: QueryArgs) -> Result<()> {
    let cache = args.cache.as_deref().map(NetworkOutputCache::open).transpose()?;
    let pipeline = Pipeline::load(&args.pipeline, cache)?;
    let queries = query_paths(&args.images)?;
    let run = pipeline.run(&pipeline.intrinsics, args.viz.as_deref());
    let bar = shared::cli::bar(queries.len(), "localizing", args.quiet);
    let (mut lines, mut reports, mut bad_input) = (String::new(), Vec::new(), Vec::new());
    for (name, path) in &queries {
        bar.set_message(name.clone());
        match run.localize_file(name, path, &bar)? {
            Ok(Localized { report, pose, .. }) => {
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
