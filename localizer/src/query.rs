//! `localizer query`: query images through the paper's pipeline against one bundle.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};

use shared::bundle::MapBundle;
use shared::camera::{camera_for_image, read_intrinsics, IntrinsicsSource};
use shared::depth::DepthPredictor;
use shared::features::{build_extractors, ExtractionConfig};
use shared::geometry::format_pose_line;
use shared::localization::stages::SccVerdict;
use shared::features::cache::FeatureCache;
use shared::localization::{localize, LocalizerConfig, MapIndex, QueryDetails, QueryImage, QueryModels, QueryReport, Stage};
use shared::model_runtime::{sha256_hex, ModelCatalog, Task};
use shared::retrieval::GlobalDescriptorModel;
use shared::semantics::Segmenter;

#[derive(Args, Debug)]
pub struct QueryArgs {
    /// The map bundle built by `mapper build`.
    #[arg(long)]
    map: PathBuf,
    /// A folder of query images, or image files.
    #[arg(long, num_args = 1.., required = true)]
    images: Vec<PathBuf>,
    /// Poses of the localized queries, `name qw qx qy qz tx ty tz` (world-to-camera).
    #[arg(long)]
    out: PathBuf,
    /// `name MODEL width height params...` per query (else EXIF, else a default focal).
    #[arg(long)]
    intrinsics: Option<PathBuf>,
    /// Models directory (else SEMLOC_MODELS); needs the map's extractor models.
    #[arg(long)]
    models: Option<PathBuf>,
    /// Per-query JSON report.
    #[arg(long)]
    report: Option<PathBuf>,
    /// Database images retrieved per query.
    #[arg(long)]
    top_k: Option<usize>,
    /// Stages to switch off: scw, scc, multi, cluster, wransac, dcv (comma-separated).
    #[arg(long, default_value = "")]
    disable: String,
    /// Write pictures here: matches kept (cyan) and rejected by SCC (red) against the best
    /// candidate, and the depth map beside the inliers coloured by DCV.
    #[arg(long)]
    viz: Option<PathBuf>,
    /// TOML file with pipeline thresholds (see LocalizerConfig).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Cache of the networks' outputs (features, keypoint labels, depth, global
    /// descriptors), keyed by each query file's content: re-running the same queries with
    /// other settings (--set, --disable, --top-k) then runs no network. Off by default, so
    /// that timings are the networks' own.
    #[arg(long, value_name = "FILE")]
    cache: Option<PathBuf>,
    /// Override one threshold, `name=value` (the LocalizerConfig field names, e.g.
    /// `--set dcv_threshold=2.5 --set scw_alpha2=2`); applied after --config.
    #[arg(long = "set", value_name = "NAME=VALUE")]
    overrides: Vec<String>,
    #[arg(long)]
    quiet: bool,
}

fn query_paths(inputs: &[PathBuf]) -> Result<Vec<(String, PathBuf)>> {
    let mut out = Vec::new();
    for p in inputs {
        if p.is_dir() {
            let mut files: Vec<PathBuf> = std::fs::read_dir(p)
                .with_context(|| format!("cannot list {}", p.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|f| f.is_file() && shared::image::has_image_extension(f))
                .collect();
            files.sort();
            for f in files {
                let name = f.strip_prefix(p).unwrap_or(&f).to_string_lossy().into_owned();
                out.push((name, f));
            }
        } else if p.is_file() {
            out.push((p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(), p.clone()));
        } else {
            bail!("query input {} does not exist", p.display());
        }
    }
    if out.is_empty() {
        bail!("no query images in {:?}", inputs);
    }
    Ok(out)
}

fn load_models(bundle: &MapBundle, catalog: Option<&ModelCatalog>, with_depth: bool, cache: Option<FeatureCache>) -> Result<QueryModels> {
    let cfg = &bundle.config;
    let extraction = ExtractionConfig {
        max_image_size: cfg["max_image_size"].as_u64().unwrap_or(1024) as u32,
        max_keypoints: cfg["max_keypoints"].as_u64().unwrap_or(4096) as usize,
        ..Default::default()
    };
    let names: Vec<String> = bundle.extractors.iter().map(|e| e.name.clone()).collect();
    let extractors = build_extractors(&names, catalog, &extraction)
        .context("the map's extractors must be available to describe queries the same way (pass --models)")?;
    for (e, rec) in extractors.iter().zip(&bundle.extractors) {
        if e.fingerprint() != rec.fingerprint {
            bail!("extractor {} differs from the one the map was built with (model or settings changed); rebuild the map or use the same models", rec.name);
        }
    }
    let seg_name = bundle.models.iter().find(|m| m.task == Task::SemanticSegmentation.as_str()).map(|m| m.name.clone());
    let segmenter = match (catalog, seg_name) {
        (Some(c), Some(n)) => Segmenter::from_catalog(c, Some(&n), extraction.max_image_size)?,
        _ => None,
    };
    let depth = match catalog {
        Some(c) if with_depth => DepthPredictor::from_catalog(c, None, extraction.max_image_size)?,
        _ => None,
    };
    let global = match (catalog, bundle.global_descriptor_kind.strip_prefix("onnx:")) {
        (Some(c), Some(n)) => GlobalDescriptorModel::from_catalog(c, Some(n), extraction.max_image_size)?,
        (None, Some(n)) => bail!("the map's global descriptors come from model '{n}': pass --models"),
        _ => None,
    };
    Ok(QueryModels { extractors, segmenter, depth, global, cache })
}

/// At most this many match lines per picture, evenly sampled, so that a person can read it.
const VIZ_MAX_LINES: usize = 150;

fn write_viz(dir: &Path, name: &str, query: &image::RgbImage, map: &MapIndex, details: &QueryDetails) -> Result<()> {
    use shared::viz::{depth_figure, matches_figure, CYAN, RED};
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let stem = Path::new(name).file_stem().map(|s| s.to_string_lossy().replace('/', "_")).unwrap_or_default();
    if let Some(best) = details.best_candidate {
        let db = &map.bundle.images[best];
        let folder = map.bundle.config["images_folder"].as_str().unwrap_or(".");
        let db_path = Path::new(folder).join(&db.name);
        let db_image = shared::image::load_rgb(&db_path).with_context(|| format!("the map's image {} is not readable", db_path.display()))?;
        let step = (details.best_matches.len() / VIZ_MAX_LINES).max(1);
        let lines: Vec<_> = details
            .best_matches
            .iter()
            .step_by(step)
            .map(|&(qk, dk, x, verdict)| {
                let q = details.features[x].keypoints[qk];
                let d = db.features[x].features.keypoints[dk];
                ((q.x, q.y), (d.x, d.y), if verdict == SccVerdict::Keep { CYAN } else { RED })
            })
            .collect();
        matches_figure(query, &db_image, &lines, 480).save(dir.join(format!("{stem}_scc.png")))?;
    }
    if let Some(depth) = &details.depth {
        let points: Vec<_> = details.dcv.iter().map(|(c, _, ok)| ((c.pixel.0 as f32, c.pixel.1 as f32), if *ok { CYAN } else { RED })).collect();
        depth_figure(query, depth, &points, 480).save(dir.join(format!("{stem}_dcv.png")))?;
    }
    Ok(())
}

pub fn run(args: QueryArgs) -> Result<()> {
    let disabled: BTreeSet<Stage> = Stage::parse_list(&args.disable)?;
    let mut config: LocalizerConfig = match &args.config {
        Some(p) => toml::from_str(&std::fs::read_to_string(p).with_context(|| format!("cannot read {}", p.display()))?)
            .with_context(|| format!("bad config file {}", p.display()))?,
        None => LocalizerConfig::default(),
    };
    if !args.overrides.is_empty() {
        let mut table = toml::Table::try_from(&config).context("cannot represent the configuration")?;
        for o in &args.overrides {
            let Some((key, value)) = o.split_once('=') else {
                bail!("--set takes NAME=VALUE, not '{o}'");
            };
            let value: toml::Value = toml::from_str::<toml::Table>(&format!("v = {value}"))
                .ok()
                .and_then(|mut t| t.remove("v"))
                .unwrap_or_else(|| toml::Value::String(value.to_string()));
            table.insert(key.trim().to_string(), value);
        }
        config = table.try_into().context("bad --set (unknown name or wrong type; names are those of LocalizerConfig)")?;
    }
    if let Some(k) = args.top_k {
        config.top_k = k;
    }
    let bundle = MapBundle::open(&args.map)?;
    let catalog = match ModelCatalog::resolve_dir(args.models.as_deref()) {
        Some(d) => Some(ModelCatalog::load(&d)?),
        None => None,
    };
    let cache = args.cache.as_deref().map(FeatureCache::open).transpose()?;
    let models = load_models(&bundle, catalog.as_ref(), !disabled.contains(&Stage::Dcv), cache)?;
    let map = MapIndex::new(bundle);
    let intrinsics = match &args.intrinsics {
        Some(p) => read_intrinsics(p)?,
        None => BTreeMap::new(),
    };
    let queries = query_paths(&args.images)?;
    let bar = if args.quiet { ProgressBar::hidden() } else { ProgressBar::new(queries.len() as u64) };
    bar.set_style(ProgressStyle::with_template("{prefix:>10} [{bar:30}] {pos}/{len} {msg} (eta {eta})").unwrap_or_else(|_| ProgressStyle::default_bar()).progress_chars("=> "));
    bar.set_prefix("localizing");
    let mut lines = String::new();
    let mut reports: Vec<QueryReport> = Vec::new();
    for (name, path) in &queries {
        bar.set_message(name.clone());
        let failed = |why: String| QueryReport { name: name.clone(), failure: Some(why), ..Default::default() };
        let decode_started = std::time::Instant::now();
        let loaded = shared::image::load_rgb(path);
        let decode_ms = decode_started.elapsed().as_secs_f64() * 1e3;
        // The cache key is the file's content, as the mapper's.
        let sha256 = match (&models.cache, &loaded) {
            (Some(_), Ok(_)) => std::fs::read(path).ok().map(|bytes| sha256_hex(&bytes)),
            _ => None,
        };
        let report = match loaded {
            Err(e) => failed(e.to_string()),
            Ok(image) => match camera_for_image(name, path, image.width(), image.height(), &intrinsics) {
                Err(e) => failed(e.to_string()),
                Ok((camera, source)) => match localize(&map, &models, &config, &disabled, &QueryImage { name, image: &image, sha256 }, &camera, source == IntrinsicsSource::File) {
                    Err(e) => failed(format!("{e}")),
                    Ok((mut report, pose, details)) => {
                        report.timings_ms.insert("decode".into(), decode_ms);
                        // Decode to pose, without the pictures of --viz.
                        report.timings_ms.insert("total".into(), decode_started.elapsed().as_secs_f64() * 1e3);
                        if let Some(dir) = &args.viz {
                            if let Err(e) = write_viz(dir, name, &image, &map, &details) {
                                bar.suspend(|| eprintln!("{name}: no pictures: {e:#}"));
                            }
                        }
                        if report.focal_source.is_empty() {
                            report.focal_source = serde_json::to_value(source).ok().and_then(|v| v.as_str().map(String::from)).unwrap_or_default();
                        }
                        if let Some(p) = pose {
                            lines += &format_pose_line(name, &p);
                            lines.push('\n');
                        }
                        report
                    }
                },
            },
        };
        if let Some(why) = &report.failure {
            bar.suspend(|| eprintln!("{name}: not localized: {why}"));
        }
        reports.push(report);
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
    Ok(())
}
