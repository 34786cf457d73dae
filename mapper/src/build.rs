//! `mapper build`: images -> features (cached) -> labels -> global descriptors -> pairs ->
//! matches -> COLMAP (pycolmap) -> labelled 3D points -> bundle (written atomically).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use nalgebra::Vector3;

use shared::bundle::{Codebook, ExtractorRecord, ImageFeatures, MapBundle, MapImage, MapPoint, ModelRecord, Observation};
use shared::camera::{camera_for_image, read_intrinsics, Camera, IntrinsicsSource};
use shared::features::cache::{labels_fingerprint, FeatureCache};
use shared::features::{build_extractors, default_extractor_names, ExtractionConfig, FeatureSet};
use shared::geometry::read_poses;
use shared::matching::{match_pairs, MatchOptions};
use shared::model_runtime::{sha256_hex, ModelCatalog, Task};
use shared::retrieval::{exhaustive_pairs, retrieval_pairs, GlobalDescriptorModel, VladCodebook, VLAD_KIND};
use shared::semantics::{majority_label, LabelSet, Segmenter, UNLABELED};
use shared::sfm::{run_colmap, SfmImage, SfmMode, SfmOptions, SfmPair};

/// Above this many images, `--pairs auto` pairs by retrieval instead of exhaustively.
const EXHAUSTIVE_PAIRS_MAX_IMAGES: usize = 40;
const DEFAULT_RETRIEVAL_PAIRS: usize = 20;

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
    #[arg(long)]
    features: Option<String>,
    /// `name MODEL width height params...` per image (COLMAP camera models).
    #[arg(long)]
    intrinsics: Option<PathBuf>,
    /// `name qw qx qy qz tx ty tz` per image (world-to-camera): triangulate at these fixed poses instead of SfM.
    #[arg(long)]
    poses: Option<PathBuf>,
    /// `exhaustive`, `retrieval:K` or `auto` (exhaustive up to 40 images).
    #[arg(long, default_value = "auto")]
    pairs: String,
    /// Longest image side the networks see.
    #[arg(long, default_value_t = 1024)]
    max_image_size: u32,
    /// Keypoints per extractor and image.
    #[arg(long, default_value_t = 4096)]
    max_keypoints: usize,
    /// Words of the VLAD codebook (when no global descriptor model is configured).
    #[arg(long, default_value_t = 64)]
    vlad_words: usize,
    /// Feature cache file (default: .semloc-cache/features.sqlite beside the bundle).
    #[arg(long)]
    cache: Option<PathBuf>,
    /// Keep COLMAP's work folder (database.db, model) here instead of deleting it.
    #[arg(long)]
    keep_work: Option<PathBuf>,
    /// Write a JSON summary of the build (seconds per stage, counts) here.
    #[arg(long)]
    report: Option<PathBuf>,
    /// No progress bars or summary.
    #[arg(long)]
    quiet: bool,
}

struct Progress {
    quiet: bool,
}

impl Progress {
    fn bar(&self, len: usize, what: &str) -> ProgressBar {
        if self.quiet {
            return ProgressBar::hidden();
        }
        let pb = ProgressBar::new(len as u64);
        pb.set_style(
            ProgressStyle::with_template("{prefix:>12} [{bar:30}] {pos}/{len} {msg} (eta {eta})")
                .unwrap_or_else(|_| ProgressStyle::default_bar())
                .progress_chars("=> "),
        );
        pb.set_prefix(what.to_string());
        pb
    }

    fn spinner(&self, what: &str) -> ProgressBar {
        if self.quiet {
            return ProgressBar::hidden();
        }
        let pb = ProgressBar::new_spinner();
        pb.set_style(ProgressStyle::with_template("{prefix:>12} {spinner} {msg} {elapsed}").unwrap_or_else(|_| ProgressStyle::default_spinner()));
        pb.set_prefix(what.to_string());
        pb.enable_steady_tick(std::time::Duration::from_millis(200));
        pb
    }

    fn say(&self, msg: &str) {
        if !self.quiet {
            eprintln!("{msg}");
        }
    }
}

/// One database image after feature extraction.
struct Extracted {
    name: String,
    sha256: String,
    camera: Camera,
    source: IntrinsicsSource,
    sets: Vec<FeatureSet>,
    labels: Vec<Vec<u8>>,
    colours: Vec<Vec<[u8; 3]>>,
    global: Vec<f32>,
}

fn list_images(dir: &Path) -> Result<(Vec<PathBuf>, Vec<PathBuf>)> {
    if !dir.is_dir() {
        bail!("image folder {} does not exist or is not a folder", dir.display());
    }
    let mut images = Vec::new();
    let mut skipped = Vec::new();
    for entry in std::fs::read_dir(dir).with_context(|| format!("cannot list {}", dir.display()))? {
        let path = entry?.path();
        if !path.is_file() {
            continue;
        }
        if shared::image::has_image_extension(&path) {
            images.push(path);
        } else {
            skipped.push(path);
        }
    }
    images.sort();
    skipped.sort();
    Ok((images, skipped))
}

fn file_name(p: &Path) -> String {
    p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default()
}

pub fn run(args: BuildArgs) -> Result<()> {
    let progress = Progress { quiet: args.quiet };
    let started = Instant::now();
    let mut timings: Vec<(&str, f64)> = Vec::new();
    let mut stage = Instant::now();
    let mut lap = |name: &'static str, timings: &mut Vec<(&str, f64)>| {
        timings.push((name, stage.elapsed().as_secs_f64()));
        stage = Instant::now();
    };

    // Inputs and models.
    let (paths, skipped) = list_images(&args.images)?;
    if !skipped.is_empty() {
        let names: Vec<String> = skipped.iter().map(|p| file_name(p)).collect();
        progress.say(&format!("skipping {} files that are not images: {}", skipped.len(), names.join(", ")));
    }
    if paths.len() < 2 {
        bail!("{} holds {} images; a map needs at least 2", args.images.display(), paths.len());
    }
    let catalog = match ModelCatalog::resolve_dir(args.models.as_deref()) {
        Some(dir) => Some(ModelCatalog::load(&dir)?),
        None => None,
    };
    let names: Vec<String> = match &args.features {
        Some(f) => f.split(',').map(|s| s.trim().to_string()).filter(|s| !s.is_empty()).collect(),
        None => default_extractor_names(catalog.as_ref()),
    };
    let config = ExtractionConfig { max_image_size: args.max_image_size, max_keypoints: args.max_keypoints, ..Default::default() };
    let extractors = build_extractors(&names, catalog.as_ref(), &config)?;
    let segmenter = match &catalog {
        Some(c) => Segmenter::from_catalog(c, None, args.max_image_size)?,
        None => None,
    };
    let global_model = match &catalog {
        Some(c) => GlobalDescriptorModel::from_catalog(c, None, args.max_image_size)?,
        None => None,
    };
    let intrinsics = match &args.intrinsics {
        Some(p) => read_intrinsics(p)?,
        None => BTreeMap::new(),
    };
    let known_poses = match &args.poses {
        Some(p) => Some(read_poses(p)?),
        None => None,
    };
    let cache_path = args.cache.clone().unwrap_or_else(|| {
        args.out.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new(".")).join(".semloc-cache/features.sqlite")
    });
    let cache = FeatureCache::open(&cache_path)?;
    progress.say(&format!(
        "mapping {} images with {} ({}{})",
        paths.len(),
        names.join("+"),
        segmenter.as_ref().map(|s| format!("segmentation {}", s.name())).unwrap_or_else(|| "no segmentation model".into()),
        global_model.as_ref().map(|g| format!(", global {}", g.name())).unwrap_or_default()
    ));
    lap("load models", &mut timings);

    // Per image: decode, camera, features (cached), labels (cached), colours.
    let bar = progress.bar(paths.len(), "features");
    let mut extracted: Vec<Extracted> = Vec::new();
    let mut corrupt: Vec<String> = Vec::new();
    let mut cache_hits = 0usize;
    for path in &paths {
        let name = file_name(path);
        bar.set_message(name.clone());
        let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
        let sha256 = sha256_hex(&bytes);
        let image = match shared::image::load_rgb(path) {
            Ok(img) => img,
            Err(e) => {
                bar.suspend(|| eprintln!("skipping corrupt image: {e}"));
                corrupt.push(name);
                bar.inc(1);
                continue;
            }
        };
        let (camera, source) = camera_for_image(&name, path, image.width(), image.height(), &intrinsics)?;
        let mut sets = Vec::new();
        let mut labels = Vec::new();
        let mut colours = Vec::new();
        let mut label_map = None;
        for ex in &extractors {
            let fp = ex.fingerprint();
            let set = match cache.get_features(&sha256, &fp)? {
                Some(s) => {
                    cache_hits += 1;
                    s
                }
                None => {
                    let s = ex.extract(&image).with_context(|| format!("feature extraction ({}) failed on {}", ex.name(), path.display()))?;
                    cache.put_features(&sha256, &fp, &s)?;
                    s
                }
            };
            let kp_labels = match &segmenter {
                Some(seg) => {
                    let key = labels_fingerprint(&fp, seg.sha256());
                    match cache.get_labels(&sha256, &key)?.filter(|l| l.len() == set.len()) {
                        Some(l) => l,
                        None => {
                            if label_map.is_none() {
                                label_map = Some(seg.segment(&image).with_context(|| format!("segmentation failed on {}", path.display()))?);
                            }
                            let map = label_map.as_ref().expect("computed above");
                            let l: Vec<u8> = set.keypoints.iter().map(|k| map.label_at(k.x, k.y)).collect();
                            cache.put_labels(&sha256, &key, &l)?;
                            l
                        }
                    }
                }
                None => vec![UNLABELED; set.len()],
            };
            colours.push(set.keypoints.iter().map(|k| shared::image::pixel_colour(&image, k.x, k.y)).collect());
            labels.push(kp_labels);
            sets.push(set);
        }
        let global = match &global_model {
            Some(g) => g.describe(&image).with_context(|| format!("global descriptor failed on {}", path.display()))?,
            None => Vec::new(),
        };
        extracted.push(Extracted { name, sha256, camera, source, sets, labels, colours, global });
        bar.inc(1);
    }
    bar.finish_and_clear();
    if !corrupt.is_empty() {
        progress.say(&format!("{} corrupt images skipped: {}", corrupt.len(), corrupt.join(", ")));
    }
    if extracted.len() < 2 {
        bail!("only {} readable images remain in {}; a map needs at least 2", extracted.len(), args.images.display());
    }
    progress.say(&format!(
        "features: {} keypoints over {} images ({} of {} feature sets from the cache {})",
        extracted.iter().flat_map(|e| e.sets.iter().map(|s| s.len())).sum::<usize>(),
        extracted.len(),
        cache_hits,
        extracted.len() * extractors.len(),
        cache_path.display()
    ));
    lap("features", &mut timings);

    // Global descriptors: the configured model, else VLAD over the first extractor.
    let (global_kind, codebook) = if let Some(g) = &global_model {
        (format!("onnx:{}", g.name()), None)
    } else {
        let first: Vec<f32> = extracted.iter().flat_map(|e| e.sets[0].descriptors.iter().copied()).collect();
        let dim = extractors[0].descriptor_dim();
        let words = args.vlad_words.min(first.len() / dim.max(1)).max(1);
        let cb = VladCodebook::train(&first, dim, words, 15, 100_000, 0)?;
        for e in &mut extracted {
            e.global = cb.describe(&e.sets[0].descriptors);
        }
        (VLAD_KIND.to_string(), Some(Codebook { kind: VLAD_KIND.into(), extractor: extractors[0].name().to_string(), dim, centroids: cb.centroids }))
    };
    lap("global descriptors", &mut timings);

    // Pairs and matches.
    let n = extracted.len();
    let pairs = match args.pairs.as_str() {
        "exhaustive" => exhaustive_pairs(n),
        "auto" if n <= EXHAUSTIVE_PAIRS_MAX_IMAGES => exhaustive_pairs(n),
        "auto" => retrieval_pairs(&extracted.iter().map(|e| e.global.clone()).collect::<Vec<_>>(), DEFAULT_RETRIEVAL_PAIRS),
        other => match other.strip_prefix("retrieval:").and_then(|k| k.parse::<usize>().ok()) {
            Some(k) if k > 0 => retrieval_pairs(&extracted.iter().map(|e| e.global.clone()).collect::<Vec<_>>(), k),
            _ => bail!("--pairs must be exhaustive, auto or retrieval:K (K > 0), not '{other}'"),
        },
    };
    let spinner = progress.spinner("matching");
    spinner.set_message(format!("{} pairs x {} extractors", pairs.len(), extractors.len()));
    // Borrowed, not copied: the descriptor sets of a map are tens of megabytes.
    let features: Vec<&[FeatureSet]> = extracted.iter().map(|e| e.sets.as_slice()).collect();
    let matches = match_pairs(&features, &pairs, &MatchOptions::default());
    spinner.finish_and_clear();
    lap("matching", &mut timings);

    // SfM: keypoints of all extractors concatenated per image.
    let offsets: Vec<Vec<usize>> = extracted
        .iter()
        .map(|e| e.sets.iter().scan(0usize, |acc, s| {
            let o = *acc;
            *acc += s.len();
            Some(o)
        }).collect())
        .collect();
    let mut camera_ids: BTreeMap<String, u32> = BTreeMap::new();
    let mut cameras: Vec<(u32, Camera, bool)> = Vec::new();
    let mut image_camera: Vec<u32> = Vec::new();
    for e in &extracted {
        // Images from the same camera and size share one camera.
        let key = format!("{:?}:{}x{}:{:?}", e.camera.model, e.camera.width, e.camera.height, e.camera.params);
        let next = cameras.len() as u32 + 1;
        let id = *camera_ids.entry(key).or_insert_with(|| {
            cameras.push((next, e.camera.clone(), e.source != IntrinsicsSource::Default));
            next
        });
        image_camera.push(id);
    }
    let mode = if known_poses.is_some() { SfmMode::Triangulate } else { SfmMode::Incremental };
    let mut sfm_images = Vec::new();
    for (i, e) in extracted.iter().enumerate() {
        let pose = match &known_poses {
            Some(p) => Some(*p.get(&e.name).with_context(|| format!("{} has no line in the poses file {}", e.name, args.poses.as_ref().map(|p| p.display().to_string()).unwrap_or_default()))?),
            None => None,
        };
        sfm_images.push(SfmImage {
            image_id: i as u32 + 1,
            name: &e.name,
            camera_id: image_camera[i],
            keypoints: e.sets.iter().flat_map(|s| s.keypoints.iter().map(|k| (k.x, k.y))).collect(),
            pose,
        });
    }
    let offsets_ref = &offsets;
    let sfm_pairs: Vec<SfmPair> = pairs
        .iter()
        .zip(&matches)
        .map(|(&(i, j), per_extractor)| SfmPair {
            image_id1: i as u32 + 1,
            image_id2: j as u32 + 1,
            matches: per_extractor
                .iter()
                .enumerate()
                .flat_map(|(x, ms)| ms.iter().map(move |m| ((offsets_ref[i][x] + m.query as usize) as u32, (offsets_ref[j][x] + m.train as usize) as u32)))
                .collect(),
        })
        .collect();
    let work_dir = match &args.keep_work {
        Some(d) => d.clone(),
        None => shared::bundle::temporary_path_for(&args.out).with_extension("work"),
    };
    let spinner = progress.spinner("COLMAP");
    spinner.set_message(format!("{} on {} images, {} matched pairs", if mode == SfmMode::Incremental { "incremental SfM" } else { "triangulation at fixed poses" }, n, sfm_pairs.iter().filter(|p| !p.matches.is_empty()).count()));
    let sfm_options = SfmOptions { num_threads: rayon::current_num_threads() as i64, refine_focal_length: mode == SfmMode::Incremental, refine_extra_params: mode == SfmMode::Incremental, ..Default::default() };
    let sfm = run_colmap(&work_dir, mode, &cameras, &sfm_images, &sfm_pairs, &sfm_options);
    spinner.finish_and_clear();
    if args.keep_work.is_none() {
        let _ = std::fs::remove_dir_all(&work_dir);
    }
    let (model, summary) = sfm.context("structure from motion failed; no bundle was written")?;
    if model.images.is_empty() || model.points.is_empty() {
        bail!("nothing was reconstructed from {} (no registered image or no 3D point); no bundle was written", args.images.display());
    }
    lap("COLMAP", &mut timings);

    // Back to the toolkit: refined cameras, poses, labelled points and observations.
    let mut images: Vec<MapImage> = extracted
        .iter()
        .enumerate()
        .map(|(i, e)| MapImage {
            name: e.name.clone(),
            camera_id: image_camera[i],
            pose: None,
            content_sha256: e.sha256.clone(),
            intrinsics_source: e.source,
            features: e.sets.iter().zip(&e.labels).map(|(s, l)| ImageFeatures { features: s.clone(), labels: l.clone(), point_ids: vec![-1; s.len()] }).collect(),
        })
        .collect();
    let mut bundle_cameras: BTreeMap<u32, Camera> = cameras.iter().map(|(id, c, _)| (*id, c.clone())).collect();
    for (id, c) in &model.cameras {
        bundle_cameras.insert(*id, c.clone());
    }
    for (id, im) in &model.images {
        let idx = (*id as usize).checked_sub(1).filter(|&k| k < images.len()).context("COLMAP returned an unknown image id")?;
        images[idx].pose = Some(im.pose);
    }
    let locate = |image: usize, point2d: usize| -> Option<(usize, usize)> {
        let offs = &offsets[image];
        let x = offs.iter().rposition(|&o| o <= point2d)?;
        let k = point2d - offs[x];
        (k < extracted[image].sets[x].len()).then_some((x, k))
    };
    let mut points = Vec::with_capacity(model.points.len());
    let mut observations = Vec::new();
    for p in model.points.values() {
        let pid = points.len() as u32;
        let mut obs = Vec::new();
        for &(img, idx) in &p.track {
            let image = img as usize - 1;
            if let Some((x, k)) = locate(image, idx as usize) {
                obs.push((image, x, k));
            }
        }
        if obs.is_empty() {
            continue;
        }
        let (label, vote_share) = majority_label(obs.iter().map(|&(i, x, k)| extracted[i].labels[x][k]));
        let mut rgb = [0u32; 3];
        for &(i, x, k) in &obs {
            let c = extracted[i].colours[x][k];
            (0..3).for_each(|t| rgb[t] += c[t] as u32);
        }
        let m = obs.len() as u32;
        points.push(MapPoint {
            xyz: Vector3::new(p.xyz.x, p.xyz.y, p.xyz.z),
            rgb: [(rgb[0] / m) as u8, (rgb[1] / m) as u8, (rgb[2] / m) as u8],
            reprojection_error: p.error,
            label,
            vote_share,
            num_observations: m,
        });
        for (i, x, k) in obs {
            images[i].features[x].point_ids[k] = pid as i64;
            observations.push(Observation { point_id: pid, image: i as u32, extractor: x as u32, keypoint: k as u32 });
        }
    }
    lap("labels", &mut timings);

    // The bundle.
    let mut models: Vec<ModelRecord> = Vec::new();
    if let Some(c) = &catalog {
        for spec in &c.models {
            let used = names.iter().any(|n| n.trim_end_matches(shared::features::ENHANCED_SUFFIX) == spec.name)
                || (spec.task == Task::SemanticSegmentation && segmenter.as_ref().is_some_and(|s| s.name() == spec.name))
                || (spec.task == Task::GlobalDescriptor && global_model.as_ref().is_some_and(|g| g.name() == spec.name));
            if used {
                models.push(ModelRecord { name: spec.name.clone(), task: spec.task.as_str().into(), sha256: spec.sha256.to_ascii_lowercase() });
            }
        }
    }
    let bundle = MapBundle {
        tool_version: env!("CARGO_PKG_VERSION").to_string(),
        created_at: chrono::Utc::now().to_rfc3339_opts(chrono::SecondsFormat::Secs, true),
        config: serde_json::json!({
            "extractors": names, "max_image_size": args.max_image_size, "max_keypoints": args.max_keypoints,
            "pairs": args.pairs, "num_pairs": pairs.len(), "sfm_mode": mode, "vlad_words": args.vlad_words,
            "images_folder": args.images.canonicalize().unwrap_or_else(|_| args.images.clone()).display().to_string(),
        }),
        models,
        labels: segmenter.as_ref().map(|s| s.labels.clone()).unwrap_or_else(LabelSet::default),
        cameras: bundle_cameras,
        extractors: extractors.iter().map(|e| ExtractorRecord { name: e.name().into(), dim: e.descriptor_dim(), fingerprint: e.fingerprint() }).collect(),
        images,
        points,
        observations,
        global_descriptor_dim: extracted.first().map(|e| e.global.len()).unwrap_or(0),
        global_descriptors: extracted.into_iter().map(|e| e.global).collect(),
        global_descriptor_kind: global_kind,
        codebook,
    };
    bundle.write(&args.out).with_context(|| format!("cannot write the bundle {}", args.out.display()))?;
    lap("write bundle", &mut timings);

    let registered = bundle.images.iter().filter(|i| i.pose.is_some()).count();
    if let Some(path) = &args.report {
        let report = serde_json::json!({
            "bundle": args.out.display().to_string(),
            "images": bundle.images.len(),
            "registered_images": registered,
            "points3d": bundle.points.len(),
            "verified_pairs": summary.verified_pairs,
            "mean_reprojection_error_px": summary.mean_reprojection_error,
            "stage_seconds": timings.iter().map(|(n, t)| (n.to_string(), *t)).collect::<std::collections::BTreeMap<String, f64>>(),
            "total_seconds": started.elapsed().as_secs_f64(),
        });
        let text = serde_json::to_string_pretty(&report)?;
        shared::files::write_atomically(path, text.as_bytes()).with_context(|| format!("cannot write the build report {}", path.display()))?;
    }
    if !args.quiet {
        eprintln!(
            "wrote {}: {registered}/{} images registered, {} 3D points, mean reprojection error {:.2} px ({} verified pairs)",
            args.out.display(),
            bundle.images.len(),
            bundle.points.len(),
            summary.mean_reprojection_error,
            summary.verified_pairs
        );
        let parts: Vec<String> = timings.iter().map(|(n, t)| format!("{n} {t:.1}s")).collect();
        eprintln!("stage times: {} | total {:.1}s", parts.join(", "), started.elapsed().as_secs_f64());
    }
    Ok(())
}
