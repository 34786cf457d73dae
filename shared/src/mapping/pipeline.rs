//! The whole of `mapper build` ([`build_map`]) and `mapper update` ([`update_map`]) as
//! library calls: the stages of this module's siblings in their order, with the timing of
//! each and what a person should hear told to a [`MappingObserver`] that the caller gives
//! (the command-line tools draw progress bars from it; a program can log or ignore it).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use super::{
    assemble_bundle, attach_points, carry_over_kept, describe_images, global_descriptors, kept_model, match_images, new_pairs, reconstruct, refine_track_keypoints, scene_changes,
    select_pairs, settle_registration, updated_bundle, BuildReport, CacheUse, ChangeReport, ChangeSettings, DescribedImage, DescribedImages, GlobalDescriptors, KnownPoses, MapSettings, MappingModels,
    PairMatches, PairSelection, Reconstruction, SfmStart, UpdatePlan, UpdateReport, UpdateStep,
};
use crate::bundle::MapBundle;
use crate::camera::Camera;
use crate::geometry::Pose;
use crate::image::file_name;
use crate::matching::Match;
use crate::network_cache::NetworkOutputCache;
use crate::sfm::{SfmMethod, HELPER_LINE_PREFIX};
use crate::{Error, Result};

/// What a mapping run tells its caller as it goes. Every method has a default that
/// ignores it, so an observer says only what it wants to hear.
pub trait MappingObserver {
    /// A stage begins: `items` when it goes image by image, else `None`; `detail` says
    /// what it works on.
    fn stage_started(&mut self, _stage: &'static str, _items: Option<usize>, _detail: &str) {}
    /// One item of the running stage is done (an image described: its file name).
    fn item_done(&mut self, _name: &str) {}
    /// A line of the running stage's progress (COLMAP's helper says where it is).
    fn progress(&mut self, _message: &str) {}
    /// The running stage has ended.
    fn stage_finished(&mut self) {}
    /// What a person following the run would like to know (counts, the summary).
    fn note(&mut self, _message: &str) {}
    /// What the user must hear even when nothing else is shown (input left out, a
    /// helper's warning): the whole line, `warning: ...`.
    fn warning(&mut self, _message: &str) {}
}

/// What the camera audit after SfM did, said so that no camera is changed or left out
/// silently: those registered again as notes, those dropped or too weakly seen to be
/// checked as warnings, by name.
fn tell_camera_audit(audit: &crate::sfm::CameraAudit, observer: &mut dyn MappingObserver) {
    let names = |list: &[String]| list.iter().take(10).cloned().collect::<Vec<_>>().join(", ");
    let moved: Vec<String> = audit.reregistered.iter().map(|c| format!("{} (moved {:.3})", c.name, c.moved)).collect();
    observer.note(&format!("camera audit: {} cameras checked against the rest of the model in {:.1} s, {} registered again{}", audit.checked, audit.seconds, moved.len(), if moved.is_empty() { String::new() } else { format!(": {}", moved.join(", ")) }));
    if !audit.dropped.is_empty() {
        observer.warning(&format!("warning: {} cameras disagreed with the rest of the model and could not be placed again; left out of the map: {}", audit.dropped.len(), names(&audit.dropped)));
    }
    if !audit.weak.is_empty() {
        observer.warning(&format!("warning: {} cameras share too few points with the rest of the model to be checked; kept as SfM placed them: {}", audit.weak.len(), names(&audit.weak)));
    }
}

/// An observer that hears nothing.
pub struct Unobserved;
impl MappingObserver for Unobserved {}

/// Seconds per stage of a run, in the order the stages ran.
pub struct StageClock {
    started: Instant,
    lap: Instant,
    pub stages: Vec<(&'static str, f64)>,
}

impl Default for StageClock {
    fn default() -> Self {
        StageClock { started: Instant::now(), lap: Instant::now(), stages: Vec::new() }
    }
}

impl StageClock {
    /// Ends the stage `name` (it began when the previous one ended).
    pub fn done(&mut self, name: &'static str) {
        self.stages.push((name, std::mem::replace(&mut self.lap, Instant::now()).elapsed().as_secs_f64()));
    }

    pub fn total_seconds(&self) -> f64 {
        self.started.elapsed().as_secs_f64()
    }

    /// `stage 1.2s, other 0.3s | total 1.5s`.
    pub fn summary(&self) -> String {
        let parts: Vec<String> = self.stages.iter().map(|(n, t)| format!("{n} {t:.1}s")).collect();
        format!("{} | total {:.1}s", parts.join(", "), self.total_seconds())
    }
}

/// [`describe_images`] as a stage of its own: one item per image, and each file that is
/// not a whole image said as a warning.
pub fn describe_observed(
    models: &MappingModels,
    cache: &NetworkOutputCache,
    paths: &[PathBuf],
    intrinsics: &BTreeMap<String, Camera>,
    observer: &mut dyn MappingObserver,
) -> Result<DescribedImages> {
    observer.stage_started("features", Some(paths.len()), "");
    let mut on_image = |path: &Path, unreadable: Option<&Error>| {
        if let Some(e) = unreadable {
            observer.warning(&format!("warning: left out of the map: {e}"));
        }
        observer.item_done(&file_name(path));
    };
    let described = describe_images(models, cache, paths, intrinsics, &mut on_image);
    observer.stage_finished();
    described
}

/// [`match_images`] as a stage of its own.
pub fn match_observed(
    images: &[DescribedImage],
    pairs: &[(usize, usize)],
    models: &MappingModels,
    cache: &NetworkOutputCache,
    observer: &mut dyn MappingObserver,
) -> Result<PairMatches> {
    observer.stage_started("matching", None, &format!("{} pairs x {} extractors", pairs.len(), models.extractors.len()));
    let matched = match_images(images, pairs, models, Some(cache));
    observer.stage_finished();
    matched
}

/// [`reconstruct`] as a stage of its own: the helper's progress lines as progress, its
/// warnings as warnings.
#[allow(clippy::too_many_arguments)]
pub fn reconstruct_observed(
    images: &[DescribedImage],
    pairs: &[(usize, usize)],
    matches: &[Vec<Vec<Match>>],
    start: SfmStart<'_>,
    refine_intrinsics: bool,
    work_dir: &Path,
    observer: &mut dyn MappingObserver,
) -> Result<Reconstruction> {
    observer.stage_started("COLMAP", None, "");
    let mut on_line = |line: &str| match line.strip_prefix(HELPER_LINE_PREFIX) {
        Some(msg) if msg.starts_with("warning:") => observer.warning(&format!("COLMAP {msg}")),
        Some(msg) => observer.progress(msg),
        None => {}
    };
    let reconstruction = reconstruct(images, pairs, matches, start, refine_intrinsics, work_dir, &mut on_line);
    observer.stage_finished();
    reconstruction
}

/// Stages 3 and 4 of a build: the global descriptor of every image, and the pairs they
/// (or the known `poses`) choose (a distributed build's match tasks choose theirs by it too).
pub fn global_descriptors_and_pairs(
    images: &mut [DescribedImage],
    models: &MappingModels,
    selection: PairSelection,
    vlad_words: usize,
    poses: Option<&BTreeMap<String, Pose>>,
) -> Result<(GlobalDescriptors, Vec<(usize, usize)>)> {
    let global = global_descriptors(images, models, vlad_words, None)?;
    Ok((global, select_pairs(selection, images, poses)?))
}

/// Everything `mapper build` is asked for, its files read.
pub struct BuildRequest<'a> {
    /// The images to map (a folder's, in name order).
    pub images: Vec<PathBuf>,
    /// Where the bundle goes; replaced only when the new one is complete.
    pub out: PathBuf,
    pub models: &'a MappingModels,
    pub settings: MapSettings,
    /// Cameras given by image name, used as given.
    pub intrinsics: BTreeMap<String, Camera>,
    /// Poses given (a poses file, or a COLMAP model): triangulated at, not estimated.
    pub known_poses: Option<KnownPoses>,
    /// How the poses are found when none are given.
    pub sfm: SfmMethod,
    /// Let SfM refine the cameras given in `intrinsics` too.
    pub refine_intrinsics: bool,
    pub cache: &'a NetworkOutputCache,
    /// COLMAP's work folder.
    pub work_dir: &'a Path,
    /// The caller's clock, with the stages it timed before (loading the models).
    pub clock: StageClock,
}

/// The map of `request.images`, written to `request.out`: features, global descriptors
/// and pairs, matches, COLMAP, the featuremetric keypoints when the settings ask, the
/// labelled points, the bundle. The report says what was made, from what, in what time.
pub fn build_map(request: BuildRequest<'_>, observer: &mut dyn MappingObserver) -> Result<(MapBundle, BuildReport)> {
    let BuildRequest { images: paths, out, models, settings, intrinsics, known_poses, sfm, refine_intrinsics, cache, work_dir, mut clock } = request;
    if paths.len() < 2 {
        return Err(Error::Invalid(format!("{} holds {} images; a map needs at least 2", settings.images_folder.display(), paths.len())));
    }
    if settings.featuremetric_keypoints && known_poses.is_none() {
        return Err(Error::Invalid("the featuremetric keypoints refine a map at known poses: give them (a poses file or a COLMAP model), or build without them".into()));
    }
    observer.note(&format!("mapping {} images with {models}", paths.len()));
    let mut described = describe_observed(models, cache, &paths, &intrinsics, observer)?;
    let unreadable = std::mem::take(&mut described.unreadable);
    if !unreadable.is_empty() {
        observer.warning(&format!("warning: {} unreadable images (corrupt or truncated) left out of the map: {}", unreadable.len(), unreadable.join(", ")));
    }
    let n = described.images.len();
    if n < 2 {
        return Err(Error::Invalid(format!("only {n} readable images remain in {}; a map needs at least 2", settings.images_folder.display())));
    }
    let (keypoints, from_cache, sets) = (described.keypoints(), described.feature_sets_from_cache(), n * models.extractors.len());
    observer.note(&format!("features: {keypoints} keypoints over {n} images ({from_cache} of {sets} feature sets from the cache {})", cache.path().display()));
    clock.done("features");

    let mut images = described.images;
    let (global, pairs) = global_descriptors_and_pairs(&mut images, models, settings.pairs, settings.vlad_words, known_poses.as_ref().map(|k| &k.poses))?;
    clock.done("global descriptors");
    let matched = match_observed(&images, &pairs, models, cache, observer)?;
    observer.note(&format!("matches: {} pairs x {} extractors ({} pairs from the cache)", pairs.len(), models.extractors.len(), matched.from_cache));
    let cache_use = CacheUse { feature_sets: sets, feature_sets_from_cache: from_cache, pairs: pairs.len(), pairs_from_cache: matched.from_cache };
    let matches = matched.matches;
    clock.done("matching");

    let start = known_poses.as_ref().map_or(SfmStart::Scratch(sfm), SfmStart::KnownPoses);
    let mut reconstruction = reconstruct_observed(&images, &pairs, &matches, start, refine_intrinsics, work_dir, observer).map_err(|e| e.context("structure from motion failed; no bundle was written"))?;
    clock.done("COLMAP");
    if let Some(audit) = &reconstruction.summary.camera_audit {
        tell_camera_audit(audit, observer);
    }
    if settings.featuremetric_keypoints {
        let patches_of = |image: usize, extractor: usize| cache.get_patches(&images[image].sha256, &models.extractors[extractor].fingerprint());
        let moves = refine_track_keypoints(&images, &reconstruction.model, patches_of).map_err(|e| e.context("cannot read the descriptor patches from the network-output cache"))?;
        // The bundle keeps the keypoints where they were detected: the map's descriptors
        // were sampled there, and the queries measure from that.
        moves.apply(&mut images);
        let again = reconstruct_observed(&images, &pairs, &matches, start, refine_intrinsics, &work_dir.join("featuremetric"), observer);
        moves.undo(&mut images);
        let again = again.map_err(|e| e.context("triangulating the points again from the featuremetric keypoints failed; no bundle was written"))?;
        observer.note(&format!(
            "featuremetric keypoints: {} of {} track keypoints moved (median {:.2} px); points {} -> {}, mean reprojection error {:.3} -> {:.3} px",
            moves.moves.len(),
            moves.track_keypoints,
            moves.median_shift_px(),
            reconstruction.model.points.len(),
            again.model.points.len(),
            reconstruction.summary.mean_reprojection_error,
            again.summary.mean_reprojection_error
        ));
        reconstruction = again;
        clock.done("featuremetric keypoints");
    }

    let points = attach_points(&reconstruction.model, &images);
    clock.done("labels");
    let bundle = assemble_bundle(images, &reconstruction, points, global, models, &settings, pairs.len())?;
    bundle.write(&out).map_err(|e| e.context(&format!("cannot write the bundle {}", out.display())))?;
    clock.done("write bundle");
    let report = BuildReport::new(&out, &bundle, &reconstruction, unreadable, cache_use, &clock.stages, clock.total_seconds());
    observer.note(&report.to_string());
    observer.note(&format!("stage times: {}", clock.summary()));
    Ok((bundle, report))
}

/// Everything `mapper update` is asked for, its files read and its plan made
/// ([`super::plan_update`]).
pub struct UpdateRequest<'a> {
    /// The map as it was, and the sha256 of its file (the new map's lineage names it).
    pub old: &'a MapBundle,
    pub old_path: &'a Path,
    pub parent_sha256: String,
    pub plan: &'a UpdatePlan,
    /// The files of the map's images that stay ([`super::kept_image_paths`]), and of the new ones.
    pub kept_paths: Vec<PathBuf>,
    pub added_paths: Vec<PathBuf>,
    /// The folder the new images came from, recorded in the lineage.
    pub added_folder: Option<PathBuf>,
    /// Surveyed poses of the new images, used as given.
    pub new_poses: Option<KnownPoses>,
    pub models: &'a MappingModels,
    pub settings: MapSettings,
    /// The cameras of the kept and new images ([`super::update_cameras`]).
    pub intrinsics: BTreeMap<String, Camera>,
    pub out: PathBuf,
    pub cache: &'a NetworkOutputCache,
    pub work_dir: &'a Path,
    /// The caller's clock, with the stages it timed before (loading the models).
    pub clock: StageClock,
}

/// What an update made: the new map, its report, and what the new images saw change.
pub struct UpdatedMap {
    pub bundle: MapBundle,
    pub report: UpdateReport,
    pub changes: Option<ChangeReport>,
}

/// The map updated as `request.plan` says without moving it, written to `request.out`:
/// the kept images' features (from the cache), the new images', the pairs with a new
/// image matched, the new images registered into the kept model (its poses and cameras
/// fixed), the points attached, the bundle, and what changed.
pub fn update_map(request: UpdateRequest<'_>, observer: &mut dyn MappingObserver) -> Result<UpdatedMap> {
    let UpdateRequest { old, old_path, parent_sha256, plan, kept_paths, added_paths, added_folder, new_poses, models, settings, intrinsics, out, cache, work_dir, mut clock } = request;
    observer.note(&format!("updating {}: {} images kept, {} removed, {} to add, with {models}", old_path.display(), plan.kept.len(), plan.removed.len(), plan.added.len()));
    let kept = describe_observed(models, cache, &kept_paths, &intrinsics, observer)?;
    if !kept.unreadable.is_empty() {
        return Err(Error::Invalid(format!("map images that are no longer readable: {} (remove them with --remove)", kept.unreadable.join(", "))));
    }
    let mut images = kept.images;
    carry_over_kept(old, plan, &mut images, &kept_paths)?;
    let first_new = images.len();
    let added = describe_observed(models, cache, &added_paths, &intrinsics, observer)?;
    if !added.unreadable.is_empty() {
        observer.warning(&format!("warning: {} unreadable images (corrupt or truncated) not added: {}", added.unreadable.len(), added.unreadable.join(", ")));
    }
    images.extend(added.images);
    let from_cache: usize = images[..first_new].iter().map(|im| im.feature_sets_from_cache).sum();
    observer.note(&format!("features: {from_cache} of {} feature sets of the map's images from the cache {}", first_new * models.extractors.len(), cache.path().display()));
    clock.done("features");

    let global = global_descriptors(&mut images, models, settings.vlad_words, old.codebook.as_ref())?;
    clock.done("global descriptors");
    // The new images' poses may be unknown: an update pairs by retrieval, also for a map
    // whose build paired by pose.
    let selection = match settings.pairs {
        PairSelection::Poses(k) => PairSelection::Retrieval(k),
        other => other,
    };
    let pairs = new_pairs(&select_pairs(selection, &images, None)?, first_new);
    let matches = match_observed(&images, &pairs, models, cache, observer)?.matches;
    clock.done("matching");

    let (start, points_retired) = kept_model(old, plan);
    let unchanged = format!("the map could not be updated; {} was not changed", old_path.display());
    let sfm_start = SfmStart::Existing { model: &start, new_poses: new_poses.as_ref() };
    let mut reconstruction = reconstruct_observed(&images, &pairs, &matches, sfm_start, false, work_dir, observer).map_err(|e| e.context(&unchanged))?;
    let registration = settle_registration(&mut reconstruction, &start, &images, first_new).map_err(|e| e.context(&unchanged))?;
    clock.done("COLMAP");

    let points = attach_points(&reconstruction.model, &images);
    clock.done("labels");
    let step = UpdateStep { parent_sha256: &parent_sha256, images_folder: added_folder, unreadable: &added.unreadable };
    let bundle = updated_bundle(old, plan, images, &reconstruction, points, global, models, &settings, pairs.len(), step)?;
    bundle.write(&out).map_err(|e| e.context(&format!("cannot write the updated bundle {}", out.display())))?;
    clock.done("write bundle");
    let changes = changes_seen(old, &bundle, first_new, observer);
    clock.done("changes");

    let report = UpdateReport::new(&out, old, &bundle, plan, points_retired, registration, &pairs, first_new, changes.as_ref(), &clock.stages, clock.total_seconds());
    if !report.images_not_registered.is_empty() {
        observer.warning(&format!("warning: {} new images could not be registered (kept unregistered): {}", report.images_not_registered.len(), report.images_not_registered.join(", ")));
    }
    observer.note(&report.to_string());
    observer.note(&format!("stage times: {}", clock.summary()));
    Ok(UpdatedMap { bundle, report, changes })
}

/// What changed ([`scene_changes`]), when new images were registered to ask. The map is
/// written by now: a report that cannot be made is a warning, not a failure.
fn changes_seen(old: &MapBundle, bundle: &MapBundle, first_new: usize, observer: &mut dyn MappingObserver) -> Option<ChangeReport> {
    if !bundle.images[first_new..].iter().any(|im| im.pose.is_some()) {
        return None;
    }
    scene_changes(old, bundle, &ChangeSettings::default()).map_err(|e| observer.warning(&format!("warning: cannot tell what changed: {e}"))).ok()
}
