//! The stages of `mapper build` that many machines can share (the driver is
//! scripts/ray_map.py): `describe` runs the networks on a list of images into a cache of
//! its own, `match` matches one share of the build's image pairs into another, and
//! `merge-caches` unites such caches into the one that `build --cache` then reads, so
//! that the build runs no network and matches no pair a task matched. Every cache row is
//! keyed by content (images' hashes, the networks' and matcher's fingerprints), so the
//! merged cache gives the build the same inputs as computing them itself.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::Args;

use shared::image::file_name;
use shared::mapping::{self, Share};
use shared::network_cache::NetworkOutputCache;

use crate::build::{NetworkArgs, PairArgs};
use shared::cli::MappingProgress;

#[derive(Args, Debug)]
pub struct DescribeArgs {
    /// Folder of database images (the build's --images).
    #[arg(long)]
    images: PathBuf,
    /// File of the names of the folder's images to describe, one per line (`#` comments);
    /// default: every image of the folder.
    #[arg(long, conflicts_with = "share")]
    list: Option<PathBuf>,
    /// Describe one share of the folder's images instead: K/N, the K-th (from 0) of N, in
    /// name order.
    #[arg(long)]
    share: Option<Share>,
    /// The network-output cache to write (created when missing).
    #[arg(long)]
    cache: PathBuf,
    #[command(flatten)]
    networks: NetworkArgs,
    /// No progress bar or summary.
    #[arg(long)]
    quiet: bool,
}

#[derive(Args, Debug)]
pub struct MatchArgs {
    /// Folder of database images (the build's --images).
    #[arg(long)]
    images: PathBuf,
    /// A cache holding every image's network outputs (from `mapper merge-caches`), read
    /// only: the pairs are chosen from it exactly as the build chooses them.
    #[arg(long)]
    cache: PathBuf,
    /// The cache to write this share's matches into (created when missing).
    #[arg(long)]
    out: PathBuf,
    /// Which share of the pairs to match: K/N, the K-th (from 0) of N.
    #[arg(long, default_value = "0/1")]
    share: Share,
    #[command(flatten)]
    networks: NetworkArgs,
    #[command(flatten)]
    pairs: PairArgs,
    /// The build's known poses (`name qw qx qy qz tx ty tz`), by which `auto` and
    /// `poses:K` pair the images as the build does.
    #[arg(long)]
    poses: Option<PathBuf>,
    /// No progress bar or summary.
    #[arg(long)]
    quiet: bool,
}

#[derive(Args, Debug)]
pub struct MergeCachesArgs {
    /// The cache to merge into (created when missing); left whole in one file, ready to be
    /// read by many `mapper match` tasks at once.
    #[arg(long)]
    into: PathBuf,
    /// Caches written by `mapper describe` and `mapper match` (or any network-output cache).
    #[arg(required = true)]
    parts: Vec<PathBuf>,
    /// No summary (a part whose rows differ from the merged cache's is still warned of).
    #[arg(long)]
    quiet: bool,
}

pub fn describe(args: DescribeArgs) -> Result<()> {
    let started = Instant::now();
    let folder = shared::image::list_images(&args.images)?.images;
    let paths = match (&args.list, args.share) {
        (Some(list), _) => listed_images(list, folder, &args.images)?,
        (None, Some(share)) => share.of(&folder),
        (None, None) => folder,
    };
    let (_, models) = args.networks.load()?;
    let cache = NetworkOutputCache::open(&args.cache)?;
    let described = mapping::describe_observed(&models, &cache, &paths, &BTreeMap::new(), &mut MappingProgress::new(args.quiet))?;
    if !args.quiet {
        let sets = described.images.len() * models.extractors.len();
        eprintln!(
            "described {} images with {models} into {} in {:.1} s ({} of {sets} feature sets were there already)",
            described.images.len(),
            cache.path().display(),
            started.elapsed().as_secs_f64(),
            described.feature_sets_from_cache()
        );
    }
    Ok(())
}

/// The images a list names, in the list's order; every name must be an image of the folder.
fn listed_images(list: &Path, folder: Vec<PathBuf>, dir: &Path) -> Result<Vec<PathBuf>> {
    let mut by_name: BTreeMap<String, PathBuf> = folder.into_iter().map(|p| (file_name(&p), p)).collect();
    let records = shared::files::read_records(list).with_context(|| format!("cannot read the image list {}", list.display()))?;
    let mut paths = Vec::with_capacity(records.len());
    let mut missing = Vec::new();
    for (line, fields) in records {
        let name = fields.join(" ");
        match by_name.remove(&name) {
            Some(path) => paths.push(path),
            None => missing.push(format!("{name} (line {line})")),
        }
    }
    if !missing.is_empty() {
        bail!("{} names {} that are not images of {} (or are listed twice): {}", list.display(), missing.len(), dir.display(), missing.join(", "));
    }
    Ok(paths)
}

pub fn match_pairs(args: MatchArgs) -> Result<()> {
    let started = Instant::now();
    let folder = shared::image::list_images(&args.images)?.images;
    let (_, models) = args.networks.load()?;
    let source = NetworkOutputCache::open_read_only(&args.cache)?;
    let described = mapping::describe_observed(&models, &source, &folder, &BTreeMap::new(), &mut MappingProgress::new(args.quiet))?;
    let mut images = described.images;
    if images.len() < 2 {
        bail!("only {} readable images in {}; a map needs at least 2", images.len(), args.images.display());
    }
    let poses = args.poses.as_deref().map(shared::geometry::read_poses).transpose()?;
    let (_, pairs) = args.pairs.select(&mut images, &models, poses.as_ref())?;
    let share = args.share.of(&pairs);
    let out = NetworkOutputCache::open(&args.out)?;
    let matched = mapping::match_observed(&images, &share, &models, &out, &mut MappingProgress::new(args.quiet))?;
    if !args.quiet {
        eprintln!(
            "matched share {} ({} of {} pairs x {} extractors) into {} in {:.1} s ({} pairs were there already)",
            args.share,
            share.len(),
            pairs.len(),
            models.extractors.len(),
            out.path().display(),
            started.elapsed().as_secs_f64(),
            matched.from_cache
        );
    }
    Ok(())
}

pub fn merge_caches(args: MergeCachesArgs) -> Result<()> {
    let into = NetworkOutputCache::open(&args.into)?;
    for part in &args.parts {
        let counts = into.merge_from(part).with_context(|| format!("cannot merge {} into {}", part.display(), args.into.display()))?;
        if counts.differing() > 0 {
            eprintln!(
                "warning: {} rows of {} differ from those already in {} (kept the earlier ones): were they computed with other networks or another ONNX Runtime?",
                counts.differing(),
                part.display(),
                args.into.display()
            );
        }
        if !args.quiet {
            let tables: Vec<String> = counts.tables.iter().map(|(t, added, same, _)| format!("{t} {added} added, {same} present")).collect();
            eprintln!("merged {}: {}", part.display(), tables.join("; "));
        }
    }
    Ok(())
}
