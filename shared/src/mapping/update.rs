//! Updating a map after a scene change (`mapper update`) without moving it: the images
//! that stay keep their poses and the map's frame, images removed take the points only
//! they observed with them, new images are registered into the existing reconstruction
//! (COLMAP continues it with the old poses and cameras fixed: [`super::SfmStart::Existing`]),
//! or places them at their surveyed poses when those are given.
//!
//! The stages around the reconstruction, each a pure function:
//! 1. [`plan_update`]: which images stay, which go, which come (refusing what cannot be);
//! 2. [`kept_model`]: the old reconstruction without the removed images, numbered as the
//!    update's images (kept ones first, in the map's order), the points that fewer than
//!    two kept images observe retired;
//! 3. [`new_pairs`]: only pairs with a new image are matched;
//! 4. [`keep_anchored`]: after COLMAP, a new image stays registered only if it is tied to
//!    the map: it shares at least [`MIN_SHARED_POINTS`] points with the map's images or
//!    with new images tied to it. (COLMAP registers a group of photos of another place
//!    among themselves, placed in the map's frame by a handful of chance matches: on a
//!    synthetic street, photos of Sacre Coeur shared 0-7 points each with the street, its
//!    own new views 139-276.)
//! 5. [`hold_unchanged`]: the kept images' poses are the map's, bit for bit, and a point
//!    whose track did not change keeps its coordinates.
//!
//! Around them, the update's wiring (`mapper update` calls these in order):
//! [`poses_of_new_images`], [`kept_image_paths`], [`update_settings`] and
//! [`update_cameras`] before the images are described, [`carry_over_kept`] after,
//! [`settle_registration`] after COLMAP (stages 4 and 5), [`updated_bundle`] and
//! [`UpdateReport`] at the end.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use super::{assemble_bundle, to_colmap, ChangeReport, DescribedImage, GlobalDescriptors, KnownPoses, MapPoints, MapSettings, MappingModels, PairSelection, Reconstruction};
use crate::bundle::{BuildConfig, LineageEntry, LineageOperation, MapBundle, ModelRecord};
use crate::camera::Camera;
use crate::colmap::{ColmapModel, ColmapPoint, INVALID_POINT3D_ID};
use crate::{Error, Result};

/// What an update does to the images of a map.
#[derive(Clone, Debug, PartialEq)]
pub struct UpdatePlan {
    /// Indices into the map's images that stay, in the map's order: image `kept[k]` of the
    /// map is image `k` of the update.
    pub kept: Vec<usize>,
    pub removed: Vec<String>,
    /// Names of the images added, in order after the kept ones.
    pub added: Vec<String>,
}

/// Checks the request against the map: every removed name is a map image, an added name
/// is not one that stays, and at least one image of the map stays.
pub fn plan_update(bundle: &MapBundle, remove: &[String], added: &[String]) -> Result<UpdatePlan> {
    let in_map: BTreeSet<&str> = bundle.images.iter().map(|im| im.name.as_str()).collect();
    let unknown: Vec<&str> = remove.iter().map(String::as_str).filter(|n| !in_map.contains(n)).collect();
    if !unknown.is_empty() {
        return Err(Error::Invalid(format!("cannot remove {}: not images of the map (`mapper inspect` lists them; `mapper export-poses` names the registered ones)", unknown.join(", "))));
    }
    let removed: BTreeSet<&str> = remove.iter().map(String::as_str).collect();
    let kept: Vec<usize> = (0..bundle.images.len()).filter(|&i| !removed.contains(bundle.images[i].name.as_str())).collect();
    if kept.is_empty() {
        return Err(Error::Invalid(format!("the update removes all {} images of the map; that is a new map: build it with `mapper build`", bundle.images.len())));
    }
    if added.is_empty() && removed.is_empty() {
        return Err(Error::Invalid("nothing to update: give --add with new images, or images to --remove".into()));
    }
    let staying: BTreeSet<&str> = kept.iter().map(|&i| bundle.images[i].name.as_str()).collect();
    let clashing: Vec<&str> = added.iter().map(String::as_str).filter(|n| staying.contains(n)).collect();
    if !clashing.is_empty() {
        return Err(Error::Invalid(format!(
            "{} already in the map: an image is named once (remove the old one with --remove to replace it, or rename the new file)",
            clashing.join(", ")
        )));
    }
    let mut seen = BTreeSet::new();
    if let Some(twice) = added.iter().find(|n| !seen.insert(n.as_str())) {
        return Err(Error::Invalid(format!("{twice} is added twice")));
    }
    Ok(UpdatePlan { kept, removed: removed.into_iter().map(str::to_string).collect(), added: added.to_vec() })
}

/// The networks of an update describe images as the map's did: the same extractors
/// (fingerprints: model file and settings, since the map's own images are described again
/// from the cache) and the same segmentation, depth and global descriptor models.
pub fn check_same_models(bundle: &MapBundle, models: &MappingModels) -> Result<()> {
    for (e, rec) in models.extractors.iter().zip(&bundle.extractors) {
        if e.fingerprint() != rec.fingerprint {
            return Err(Error::Invalid(format!(
                "extractor {} is not the one the map was built with (another model file, variant or settings): pass the models directory the map was built with",
                rec.name
            )));
        }
    }
    let key = |r: &ModelRecord| (r.task.clone(), r.name.clone(), r.sha256.clone(), r.variant.as_ref().map(|v| v.sha256.clone()));
    let mut want: Vec<_> = bundle.models.iter().map(key).collect();
    let mut have: Vec<_> = models.records.iter().map(key).collect();
    want.sort();
    have.sort();
    if want != have {
        let describe = |records: &[ModelRecord]| records.iter().map(ModelRecord::describe).collect::<Vec<_>>().join(", ");
        return Err(Error::Invalid(format!(
            "the models directory does not hold the networks the map was built with (map: {}; here: {}): pass the models directory the map was built with",
            describe(&bundle.models),
            describe(&models.records)
        )));
    }
    Ok(())
}

/// The old reconstruction as the update's start (see the module documentation), and how
/// many of the map's points were retired.
pub fn kept_model(bundle: &MapBundle, plan: &UpdatePlan) -> (ColmapModel, usize) {
    let old = to_colmap(bundle);
    // Old image id (index + 1) to the update's.
    let renumber: BTreeMap<u32, u32> = plan.kept.iter().enumerate().map(|(k, &i)| (i as u32 + 1, k as u32 + 1)).collect();
    let mut model = ColmapModel { cameras: old.cameras.clone(), ..Default::default() };
    for (id, im) in &old.images {
        if let Some(&new_id) = renumber.get(id) {
            model.images.insert(new_id, im.clone());
        }
    }
    let mut retired = 0;
    for (pid, p) in &old.points {
        let track: Vec<(u32, u32)> = p.track.iter().filter_map(|&(img, k)| renumber.get(&img).map(|&n| (n, k))).collect();
        let images: BTreeSet<u32> = track.iter().map(|t| t.0).collect();
        if images.len() < 2 {
            retired += 1;
            for &(img, k) in &track {
                if let Some(im) = model.images.get_mut(&img) {
                    im.points2d[k as usize].2 = INVALID_POINT3D_ID;
                }
            }
            continue;
        }
        model.points.insert(*pid, ColmapPoint { track, ..p.clone() });
    }
    (model, retired)
}

/// The pairs of `all` (indices into the update's images) that involve an image from
/// `first_new` on.
pub fn new_pairs(all: &[(usize, usize)], first_new: usize) -> Vec<(usize, usize)> {
    all.iter().copied().filter(|&(i, j)| i >= first_new || j >= first_new).collect()
}

/// Points a new image must share with the map (or with new images tied to it) to be
/// taken as registered into it: COLMAP's own minimum of 2D-3D inliers for registering an
/// image (`abs_pose_min_num_inliers`).
pub const MIN_SHARED_POINTS: usize = 30;

/// Removes from `model` the images from id `first_new_id` on that are not tied to the
/// images before it (see the module documentation), with their observations and the
/// points left with fewer than two images; returns the ids removed.
pub fn keep_anchored(model: &mut ColmapModel, first_new_id: u32) -> Vec<u32> {
    let mut tied: BTreeSet<u32> = model.images.keys().copied().filter(|&id| id < first_new_id).collect();
    let mut pending: BTreeSet<u32> = model.images.keys().copied().filter(|&id| id >= first_new_id).collect();
    loop {
        let mut shared: BTreeMap<u32, usize> = BTreeMap::new();
        for p in model.points.values() {
            let images: BTreeSet<u32> = p.track.iter().map(|t| t.0).collect();
            if images.iter().any(|i| tied.contains(i)) {
                for i in images.iter().filter(|i| pending.contains(i)) {
                    *shared.entry(*i).or_default() += 1;
                }
            }
        }
        let joining: Vec<u32> = shared.into_iter().filter(|&(_, n)| n >= MIN_SHARED_POINTS).map(|(i, _)| i).collect();
        if joining.is_empty() {
            break;
        }
        for i in joining {
            pending.remove(&i);
            tied.insert(i);
        }
    }
    for id in &pending {
        model.images.remove(id);
    }
    model.points.retain(|_, p| {
        p.track.retain(|t| !pending.contains(&t.0));
        p.track.iter().map(|t| t.0).collect::<BTreeSet<u32>>().len() >= 2
    });
    let alive: BTreeSet<u64> = model.points.keys().copied().collect();
    for im in model.images.values_mut() {
        for p in &mut im.points2d {
            if p.2 != INVALID_POINT3D_ID && !alive.contains(&p.2) {
                p.2 = INVALID_POINT3D_ID;
            }
        }
    }
    pending.into_iter().collect()
}

/// What [`hold_unchanged`] found.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct HeldMap {
    /// The largest change COLMAP made to a kept image's camera centre before it was set
    /// back (0 when the fixed poses stayed fixed, as they should).
    pub largest_pose_drift: f64,
    /// Points of the map whose tracks are unchanged, at their old coordinates.
    pub points_kept: usize,
    /// Points whose tracks changed (extended by new images, or merged) or that are new.
    pub points_changed: usize,
    /// Points of the map that COLMAP's filters dropped while continuing it (for example
    /// under its 1.5 deg triangulation angle, which a map triangulated at known poses
    /// need not meet), put back as they were: no keypoint of theirs went to another point.
    pub points_restored: usize,
}

/// Sets the kept images' poses of `model` to those of `start` exactly, gives each point
/// with the same track as a point of `start` that point's coordinates and error, and
/// puts back the points of `start` that COLMAP dropped whose keypoints no other point
/// took. A kept image that COLMAP dropped is an error.
pub fn hold_unchanged(model: &mut ColmapModel, start: &ColmapModel) -> Result<HeldMap> {
    let mut held = HeldMap::default();
    for (id, old) in &start.images {
        let image = model.images.get_mut(id).ok_or_else(|| Error::Invalid(format!("COLMAP lost the map image {} while continuing the map", old.name)))?;
        held.largest_pose_drift = held.largest_pose_drift.max(image.pose.position_error(&old.pose));
        image.pose = old.pose;
    }
    let key = |track: &[(u32, u32)]| -> Vec<(u32, u32)> {
        let mut t = track.to_vec();
        t.sort_unstable();
        t
    };
    let old_points: BTreeMap<Vec<(u32, u32)>, &ColmapPoint> = start.points.values().map(|p| (key(&p.track), p)).collect();
    let mut present: BTreeSet<Vec<(u32, u32)>> = BTreeSet::new();
    let mut taken: BTreeSet<(u32, u32)> = BTreeSet::new();
    for p in model.points.values_mut() {
        let k = key(&p.track);
        match old_points.get(&k) {
            Some(old) => {
                p.xyz = old.xyz;
                p.error = old.error;
                held.points_kept += 1;
            }
            None => held.points_changed += 1,
        }
        taken.extend(k.iter().copied());
        present.insert(k);
    }
    let mut next_id = model.points.keys().next_back().map_or(0, |&id| id + 1);
    for (k, old) in &old_points {
        if present.contains(k) || k.iter().any(|t| taken.contains(t)) {
            continue;
        }
        for &(image, index) in k {
            if let Some(p) = model.images.get_mut(&image).and_then(|im| im.points2d.get_mut(index as usize)) {
                p.2 = next_id;
            }
        }
        model.points.insert(next_id, (*old).clone());
        next_id += 1;
        held.points_restored += 1;
    }
    Ok(held)
}

/// The surveyed poses of `file` for the images added (`added`: their names), each of
/// which must have one.
pub fn poses_of_new_images(file: &Path, added: &[String]) -> Result<KnownPoses> {
    let poses = crate::geometry::read_poses(file)?;
    let missing: Vec<&str> = added.iter().map(String::as_str).filter(|n| !poses.contains_key(*n)).collect();
    if let Some(first) = missing.first() {
        return Err(Error::Invalid(format!(
            "{} new images have no pose in {} (e.g. {first}): give a pose for every image of --add, or leave --poses out to register them by SfM",
            missing.len(),
            file.display()
        )));
    }
    Ok(KnownPoses { file: file.to_path_buf(), poses })
}

/// Where the map's kept images are: where the build or update that added each found it,
/// or all in `folder`. Each must still be there (that it is the same file is checked when
/// it is read: [`carry_over_kept`]).
pub fn kept_image_paths(bundle: &MapBundle, plan: &UpdatePlan, folder: Option<&Path>) -> Result<Vec<PathBuf>> {
    let recorded = bundle.image_paths();
    let mut paths = Vec::with_capacity(plan.kept.len());
    for &i in &plan.kept {
        let name = &bundle.images[i].name;
        let path = match folder {
            Some(dir) => dir.join(name),
            None => recorded.get(name).cloned().ok_or_else(|| Error::Invalid(format!("the map does not record where its image {name} was added from: pass --map-images with the folder that holds the map's images")))?,
        };
        if !path.is_file() {
            return Err(Error::Invalid(format!(
                "the map's image {} is missing: the map's images must stay where they were added from (or pass --map-images with one folder that holds them all)",
                path.display()
            )));
        }
        paths.push(path);
    }
    Ok(paths)
}

/// The settings the map was built with, which its update keeps.
pub fn update_settings(bundle: &MapBundle) -> Result<MapSettings> {
    Ok(MapSettings {
        images_folder: bundle.config.images_folder.clone(),
        extraction: bundle.config.extraction(),
        pairs: bundle.config.pairs.parse::<PairSelection>().map_err(|e| Error::Invalid(format!("the map's pair selection '{}': {e}", bundle.config.pairs)))?,
        vlad_words: bundle.config.vlad_words,
        featuremetric_keypoints: bundle.config.featuremetric_keypoints,
    })
}

/// The cameras to describe the update's images with: the map's own for the kept images,
/// `given` (the user's intrinsics, used as given) for the new ones.
pub fn update_cameras(bundle: &MapBundle, plan: &UpdatePlan, mut given: BTreeMap<String, Camera>) -> BTreeMap<String, Camera> {
    for &i in &plan.kept {
        let im = &bundle.images[i];
        if let Some(camera) = bundle.cameras.get(&im.camera_id) {
            given.insert(im.name.clone(), camera.clone());
        }
    }
    given
}

/// The kept images as described again (`images`, read from `paths`): each must be the
/// file the map was built with, and keeps where its camera came from.
pub fn carry_over_kept(bundle: &MapBundle, plan: &UpdatePlan, images: &mut [DescribedImage], paths: &[PathBuf]) -> Result<()> {
    for ((im, &i), path) in images.iter_mut().zip(&plan.kept).zip(paths) {
        let was = &bundle.images[i];
        if im.sha256 != was.content_sha256 {
            return Err(Error::Invalid(format!(
                "{} is not the image the map was built with (its content changed); remove it with --remove and add the new file under another name",
                path.display()
            )));
        }
        im.intrinsics_source = was.intrinsics_source;
        im.exif_camera = was.exif_camera.clone();
    }
    Ok(())
}

/// What COLMAP's continuation of the map gave, once settled.
#[derive(Clone, Debug, PartialEq)]
pub struct Registration {
    pub held: HeldMap,
    /// New images not registered into the map (they stay in it, unregistered).
    pub not_registered: Vec<String>,
}

/// Stages 4 and 5 on COLMAP's continuation of `start`: the new images (from `first_new`
/// on in `images`) not tied to the map are unregistered, then the kept images and the
/// unchanged points are held. An update that adds images none of which is tied to the
/// map is refused.
pub fn settle_registration(reconstruction: &mut Reconstruction, start: &ColmapModel, images: &[DescribedImage], first_new: usize) -> Result<Registration> {
    let untied = keep_anchored(&mut reconstruction.model, first_new as u32 + 1);
    let not_registered: Vec<String> = (first_new..images.len()).filter(|&i| !reconstruction.model.images.contains_key(&(i as u32 + 1))).map(|i| images[i].name.clone()).collect();
    if first_new < images.len() && not_registered.len() == images.len() - first_new {
        return Err(Error::Invalid(format!(
            "none of the {} new images could be registered into the map ({} were registered by COLMAP only among themselves, sharing fewer than {MIN_SHARED_POINTS} points with the map): do they show the same place as the map's images?",
            not_registered.len(),
            untied.len()
        )));
    }
    let held = hold_unchanged(&mut reconstruction.model, start)?;
    Ok(Registration { held, not_registered })
}

/// Where an update's step in the map's lineage comes from.
pub struct UpdateStep<'a> {
    /// The sha256 of the map file updated.
    pub parent_sha256: &'a str,
    /// The folder the new images came from.
    pub images_folder: Option<PathBuf>,
    /// New images left out because they are not whole images.
    pub unreadable: &'a [String],
}

/// The updated map: the old one's settings, creation time and lineage, with this step
/// appended; `pairs` is how many pairs the update matched.
#[allow(clippy::too_many_arguments)]
pub fn updated_bundle(
    old: &MapBundle,
    plan: &UpdatePlan,
    images: Vec<DescribedImage>,
    reconstruction: &Reconstruction,
    points: MapPoints,
    global: GlobalDescriptors,
    models: &MappingModels,
    settings: &MapSettings,
    pairs: usize,
    step: UpdateStep<'_>,
) -> Result<MapBundle> {
    let mut bundle = assemble_bundle(images, reconstruction, points, global, models, settings, pairs)?;
    bundle.config = BuildConfig { num_pairs: old.config.num_pairs + pairs, images_folder: old.config.images_folder.clone(), ..old.config.clone() };
    bundle.created_at = old.created_at.clone();
    bundle.lineage = old.lineage.clone();
    let mut entry = LineageEntry::now(LineageOperation::Update, Some(step.parent_sha256.to_string()));
    entry.images_added = plan.added.iter().filter(|n| !step.unreadable.contains(n)).cloned().collect();
    entry.images_folder = step.images_folder;
    entry.images_removed = plan.removed.clone();
    bundle.lineage.push(entry);
    Ok(bundle)
}

/// What an update did, for people (`Display`) and (`--report`) for tools.
#[derive(Clone, Debug, serde::Serialize)]
pub struct UpdateReport {
    pub bundle: PathBuf,
    pub parent_sha256: String,
    pub images_kept: usize,
    pub images_added: Vec<String>,
    /// New images COLMAP could not register (they stay in the map, unregistered).
    pub images_not_registered: Vec<String>,
    pub images_removed: Vec<String>,
    pub points_retired: usize,
    pub points_before: usize,
    pub points_after: usize,
    pub held: HeldMap,
    pub pairs_matched: usize,
    /// Map images in at least one of those pairs (the others only carry their points).
    pub map_images_paired: usize,
    /// What the new images no longer see of the map (`mapper changes`), when images were added.
    pub changed_areas: Option<usize>,
    pub changed_views: Vec<String>,
    pub stage_seconds: BTreeMap<String, f64>,
    pub total_seconds: f64,
}

impl UpdateReport {
    /// The report of the update of `old` into `bundle` (written to `path`), which matched
    /// `pairs` (the update's image indices; the map's images are those before `first_new`).
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        path: &Path,
        old: &MapBundle,
        bundle: &MapBundle,
        plan: &UpdatePlan,
        points_retired: usize,
        registration: Registration,
        pairs: &[(usize, usize)],
        first_new: usize,
        changes: Option<&ChangeReport>,
        stage_seconds: &[(&str, f64)],
        total_seconds: f64,
    ) -> Self {
        UpdateReport {
            bundle: path.to_path_buf(),
            parent_sha256: bundle.lineage.last().and_then(|s| s.parent_sha256.clone()).unwrap_or_default(),
            images_kept: plan.kept.len(),
            images_added: bundle.lineage.last().map(|s| s.images_added.clone()).unwrap_or_default(),
            images_not_registered: registration.not_registered,
            images_removed: plan.removed.clone(),
            points_retired,
            points_before: old.points.len(),
            points_after: bundle.points.len(),
            held: registration.held,
            pairs_matched: pairs.len(),
            map_images_paired: pairs.iter().flat_map(|&(i, j)| [i, j]).filter(|&i| i < first_new).collect::<BTreeSet<usize>>().len(),
            changed_areas: changes.map(|c| c.areas.len()),
            changed_views: changes.map(|c| c.changed_views().map(|v| v.name.clone()).collect()).unwrap_or_default(),
            stage_seconds: stage_seconds.iter().map(|(n, t)| (n.to_string(), *t)).collect(),
            total_seconds,
        }
    }
}

impl std::fmt::Display for UpdateReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "wrote {}: {} images kept at their poses (largest drift before holding {:.2e}), {} added, {} removed; points {} -> {} ({} retired, {} kept as they were, {} put back after COLMAP dropped them, {} new or extended)",
            self.bundle.display(),
            self.images_kept,
            self.held.largest_pose_drift,
            self.images_added.len() - self.images_not_registered.len(),
            self.images_removed.len(),
            self.points_before,
            self.points_after,
            self.points_retired,
            self.held.points_kept,
            self.held.points_restored,
            self.held.points_changed
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::colmap::ColmapImage;
    use crate::geometry::Pose;
    use nalgebra::Vector3;

    /// Images 1-2 are the map's; 3 shares `shared3` points with them, 4 shares 40 with 3
    /// only, 5 shares `shared5` with the map.
    fn model(shared3: usize, shared5: usize) -> ColmapModel {
        let mut m = ColmapModel::default();
        for id in 1..=5u32 {
            let pose = Pose { translation: Vector3::new(id as f64, 0.0, 0.0), ..Pose::identity() };
            m.images.insert(id, ColmapImage { name: format!("im{id}"), camera_id: 1, pose, points2d: vec![(0.0, 0.0, INVALID_POINT3D_ID); 200] });
        }
        let mut next = 0u64;
        let mut add = |m: &mut ColmapModel, images: &[u32]| {
            let k = next as u32;
            let track = images.iter().map(|&i| (i, k)).collect::<Vec<_>>();
            for &(i, kp) in &track {
                m.images.get_mut(&i).unwrap().points2d[kp as usize].2 = next;
            }
            m.points.insert(next, ColmapPoint { xyz: Vector3::new(0.0, 0.0, next as f64), rgb: [0; 3], error: 0.5, track });
            next += 1;
        };
        for _ in 0..50 {
            add(&mut m, &[1, 2]);
        }
        for _ in 0..shared3 {
            add(&mut m, &[1, 3]);
        }
        for _ in 0..40 {
            add(&mut m, &[3, 4]);
        }
        for _ in 0..shared5 {
            add(&mut m, &[2, 5]);
        }
        m
    }

    #[test]
    fn new_images_are_kept_only_when_tied_to_the_map_directly_or_through_each_other() {
        let mut m = model(MIN_SHARED_POINTS, MIN_SHARED_POINTS - 1);
        assert_eq!(keep_anchored(&mut m, 3), [5]);
        assert_eq!(m.images.keys().copied().collect::<Vec<_>>(), [1, 2, 3, 4], "4 is tied through 3");
        assert!(m.points.values().all(|p| p.track.iter().all(|t| t.0 != 5)));
        assert!(m.images[&2].points2d.iter().all(|p| p.2 == INVALID_POINT3D_ID || m.points.contains_key(&p.2)), "no 2D point refers to a removed point");
        // One point short, the whole group 3-4 is left out.
        let mut m = model(MIN_SHARED_POINTS - 1, 0);
        assert_eq!(keep_anchored(&mut m, 3), [3, 4, 5]);
        assert_eq!(m.points.len(), 50);
    }

    #[test]
    fn kept_poses_and_unchanged_points_are_held_and_a_lost_image_is_an_error() {
        let start = model(MIN_SHARED_POINTS, 0);
        let mut after = start.clone();
        after.images.get_mut(&1).unwrap().pose.translation.x += 1e-7;
        for p in after.points.values_mut() {
            p.xyz.x += 1e-6;
        }
        // Point 0's track grows by an observation of image 4: it may move.
        after.points.get_mut(&0).unwrap().track.push((4, 199));
        let held = hold_unchanged(&mut after, &start).unwrap();
        assert_eq!(after.images[&1].pose, start.images[&1].pose);
        assert!((held.largest_pose_drift - 1e-7).abs() < 1e-12);
        assert_eq!((held.points_kept, held.points_changed), (start.points.len() - 1, 1));
        assert_eq!(after.points[&1].xyz, start.points[&1].xyz);
        assert_ne!(after.points[&0].xyz, start.points[&0].xyz);
        // A point COLMAP dropped comes back, unless one of its keypoints went elsewhere.
        let mut dropped = start.clone();
        dropped.points.remove(&1);
        let moved = dropped.points.remove(&2).unwrap();
        dropped.points.insert(1000, ColmapPoint { track: vec![moved.track[0], (5, 150)], ..moved });
        let held = hold_unchanged(&mut dropped, &start).unwrap();
        assert_eq!(held.points_restored, 1);
        assert!(dropped.points.values().any(|p| p.track == start.points[&1].track && p.xyz == start.points[&1].xyz));
        assert!(!dropped.points.values().any(|p| p.track == start.points[&2].track));
        after.images.remove(&2);
        assert!(hold_unchanged(&mut after, &start).unwrap_err().to_string().contains("lost the map image im2"));
    }

    #[test]
    fn only_pairs_with_a_new_image_are_matched() {
        assert_eq!(new_pairs(&[(0, 1), (0, 3), (1, 2), (2, 4), (3, 4)], 3), [(0, 3), (2, 4), (3, 4)]);
    }
}
