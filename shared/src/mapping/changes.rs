//! What changed between two maps of the same place (`mapper changes OLD NEW`, and the
//! report of `mapper update`): the parts of the old map that the new images look at but
//! no longer see.
//!
//! Counting the old points that SfM did not extend to the new images does not tell a
//! changed facade from an unchanged one: on the synthetic street, 71 % of the points of
//! unchanged facades were not re-observed, against 92 % on repainted ones (track
//! extension needs a match that survives two-view geometry and COLMAP's own filters).
//! The check here asks each new view directly, point by point:
//!
//! 1. **Expected**: a new view J expects an old point P when P projects inside J (not
//!    within [`ChangeSettings::border_fraction`] of its border, where the networks'
//!    descriptors see the padding), in front of it, and looks there much as it did to an old view of P: the rays within
//!    [`ChangeSettings::max_view_angle_deg`], the surface around P (its normal from the
//!    old points near it) not seen beyond [`ChangeSettings::max_incidence_deg`], and the
//!    patch's image size, across and along its tilt, within
//!    [`ChangeSettings::max_scale_change`] of the old view's (local descriptors survive
//!    about an octave; on the synthetic street, views along a sidewalk made the facades
//!    beside and far ahead of them look 85-95 % vanished without these tests); and no
//!    point of either map lies in front of P in J near its projection (a parked car, a
//!    tree, another building: P is occluded, not gone). Points the old map labels
//!    as dynamic objects are not asked about where its calibration says that class moves
//!    (as SCC decides): they are expected to.
//! 2. **Seen**: the nearest neighbour of P's old descriptor (from that old view) among
//!    all the keypoints of J, of the same extractor, lies within the search radius of the
//!    projection. No similarity threshold: a descriptor that still describes the place
//!    finds its point, and on a repainted wall its nearest neighbour is elsewhere (by
//!    chance within the radius about once in a thousand). A threshold calibrated on the
//!    map's own tracks did not separate: the tracks are pairs that matched, and
//!    R2D2's similarity to the new views ran at a median of 0.54 on unchanged facades
//!    and 0.50 on repainted ones.
//! 3. **Vanished**: expected by at least one new view and seen by none.
//!
//! Not every unchanged point is found again (detectors do not fire twice on everything,
//! viewpoints differ), and how often a trial (an old point asked of a new view) misses
//! depends on the pair of views (old view looked up, new view asked) as much as on the
//! scene. So the decision is relative: each neighbourhood (the asked points within
//! [`ChangeSettings::neighbourhood_fraction`] of the scene scale of an asked point) is
//! compared with what its own pairs miss elsewhere, leaving it out. It changed when it
//! misses significantly more (a one-sided binomial test at
//! [`ChangeSettings::significance`], corrected for the number of disjoint regions of that
//! size) and at least halfway from that rate to all. The centres of changed
//! neighbourhoods, linked within the radius, are the changed areas; an old view changed
//! when it observes at least [`ChangeSettings::min_points`] points of one.

use std::collections::{BTreeMap, BTreeSet};

use nalgebra::Vector3;
use rayon::prelude::*;
use serde::Serialize;

use crate::bundle::MapBundle;
use crate::{Error, Result};

/// The knobs of the change check; none depends on the scene's size or units.
#[derive(Clone, Debug, Serialize)]
pub struct ChangeSettings {
    /// Largest angle between an old view's ray to a point and a new view's.
    pub max_view_angle_deg: f64,
    /// Largest angle between a new view's ray to a point and the surface normal there.
    pub max_incidence_deg: f64,
    /// Largest ratio (either way) between the image size of the patch around a point in a
    /// new view and in the old one, across its tilt (the distance ratio) and along it
    /// (with the foreshortening, from the normal).
    pub max_scale_change: f64,
    /// Projections closer to the border than this fraction of the longer image side are not
    /// asked about: the networks' descriptors there see the padding.
    pub border_fraction: f64,
    /// The radius searched around a projection, as a fraction of the image diagonal.
    pub search_radius_fraction: f64,
    /// A point observed by the new view closer than this fraction of P's depth, within
    /// [`Self::occluder_radius_factor`] search radii of P's projection, hides P. An
    /// occluder close to the surface behind it still hides it from a view at another
    /// angle: on Herz-Jesus, a false changed area of 41 points lay on the wall beside a
    /// downpipe that stands a little in front of it (the wall about 4 m from the views),
    /// which a ratio of 0.8 did not count as an occluder; at 0.9 that area is gone,
    /// with the same verdicts on the synthetic street (seeds 7-9) and 5-11 % fewer points
    /// asked on every set.
    pub occluder_depth_ratio: f64,
    pub occluder_radius_factor: f64,
    /// The radius of a neighbourhood, as a fraction of the scene scale ([`MapBundle::scene_scale`]).
    pub neighbourhood_fraction: f64,
    /// The family-wise false-alarm rate of the neighbourhood test.
    pub significance: f64,
    /// Fewest trials for a neighbourhood (or points for a view) to be judged at all.
    pub min_points: usize,
}

impl Default for ChangeSettings {
    fn default() -> Self {
        ChangeSettings {
            max_view_angle_deg: 30.0,
            max_incidence_deg: 70.0,
            max_scale_change: 2.0,
            border_fraction: 0.05,
            search_radius_fraction: 0.005,
            occluder_depth_ratio: 0.9,
            occluder_radius_factor: 4.0,
            neighbourhood_fraction: 0.1,
            significance: 1e-3,
            min_points: 10,
        }
    }
}

/// What became of one old point.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum PointFate {
    /// No new view looks at it (or only views for which it is hidden), or a dynamic object.
    NotCovered,
    Kept,
    Vanished,
}

/// One old view: how many of its points the new views should see, and how many they do not.
#[derive(Clone, Debug, Serialize)]
pub struct ViewChange {
    pub name: String,
    pub points: usize,
    pub expected: usize,
    pub vanished: usize,
    /// vanished / expected, when at least `min_points` were expected.
    pub vanished_fraction: Option<f64>,
    /// Ids of the changed areas it observes (at least `min_points` of its points in them).
    pub areas: Vec<usize>,
    pub changed: bool,
}

/// A connected group of changed cells.
#[derive(Clone, Debug, Serialize)]
pub struct ChangedArea {
    pub id: usize,
    /// Bounding box and centroid of its vanished points, map frame.
    pub min: [f64; 3],
    pub max: [f64; 3],
    pub centroid: [f64; 3],
    pub expected: usize,
    pub vanished: usize,
    pub vanished_fraction: f64,
    /// The old views that observe it.
    pub views: Vec<String>,
    /// The ids of the old points asked about in it.
    pub point_ids: Vec<usize>,
}

#[derive(Clone, Debug, Serialize)]
pub struct ChangeReport {
    /// The new map's images the check asked (registered, not in the old map).
    pub new_views: Vec<String>,
    /// Images of both maps whose poses were compared to check the frame.
    pub shared_images: usize,
    pub points: usize,
    pub points_expected: usize,
    pub points_vanished: usize,
    /// Points of dynamic objects, not asked about.
    pub points_dynamic: usize,
    /// The fraction of all trials (an old point asked of a new view) that missed.
    pub baseline_vanished_fraction: f64,
    /// The radius of a neighbourhood, map units.
    pub neighbourhood_radius: f64,
    pub neighbourhoods_judged: usize,
    pub areas: Vec<ChangedArea>,
    pub views: Vec<ViewChange>,
    pub settings: ChangeSettings,
    /// Per old point (in the JSON as the ids of the vanished and of the kept points).
    #[serde(rename = "point_ids", serialize_with = "serialize_fates")]
    pub fates: Vec<PointFate>,
}

fn serialize_fates<S: serde::Serializer>(fates: &[PointFate], s: S) -> std::result::Result<S::Ok, S::Error> {
    use serde::ser::SerializeMap;
    let ids = |fate: PointFate| fates.iter().enumerate().filter(|(_, f)| **f == fate).map(|(i, _)| i).collect::<Vec<usize>>();
    let mut map = s.serialize_map(Some(2))?;
    map.serialize_entry("vanished", &ids(PointFate::Vanished))?;
    map.serialize_entry("kept", &ids(PointFate::Kept))?;
    map.end()
}

impl ChangeReport {
    pub fn changed_views(&self) -> impl Iterator<Item = &ViewChange> {
        self.views.iter().filter(|v| v.changed)
    }
}

/// An old point a new view should see: where it projects, and the old keypoint to look for.
struct Expectation {
    point: usize,
    view: usize,
    /// In the new map.
    extractor: usize,
    old_image: usize,
    old_extractor: usize,
    keypoint: usize,
    x: f64,
    y: f64,
    /// The old view nearest in direction over all extractors: the trial's pair is (it, view).
    pair_image: usize,
}

/// Points of one image bucketed by pixel, for the points within a radius of a pixel.
struct PixelGrid {
    radius: f64,
    xy: Vec<(f32, f32)>,
    buckets: BTreeMap<(i64, i64), Vec<usize>>,
}

impl PixelGrid {
    fn new(xy: impl Iterator<Item = (f32, f32)>, radius: f64) -> Self {
        let xy: Vec<(f32, f32)> = xy.collect();
        let mut buckets: BTreeMap<(i64, i64), Vec<usize>> = BTreeMap::new();
        for (i, &(x, y)) in xy.iter().enumerate() {
            buckets.entry(((x as f64 / radius).floor() as i64, (y as f64 / radius).floor() as i64)).or_default().push(i);
        }
        PixelGrid { radius, xy, buckets }
    }

    /// Whether some point within the radius of (x, y) passes `test` (given its index).
    fn any_within(&self, x: f64, y: f64, mut test: impl FnMut(usize) -> bool) -> bool {
        let (cx, cy) = ((x / self.radius).floor() as i64, (y / self.radius).floor() as i64);
        let r2 = self.radius * self.radius;
        for bx in cx - 1..=cx + 1 {
            for by in cy - 1..=cy + 1 {
                for &i in self.buckets.get(&(bx, by)).map(Vec::as_slice).unwrap_or(&[]) {
                    let (px, py) = self.xy[i];
                    if (px as f64 - x).powi(2) + (py as f64 - y).powi(2) <= r2 && test(i) {
                        return true;
                    }
                }
            }
        }
        false
    }
}

/// Map points bucketed in cubes of the search radius, for the points within it of a place.
struct PointGrid<'a> {
    radius: f64,
    points: &'a [crate::bundle::MapPoint],
    cells: BTreeMap<[i64; 3], Vec<usize>>,
}

impl<'a> PointGrid<'a> {
    /// The points `ids` of `points`.
    fn new(points: &'a [crate::bundle::MapPoint], ids: impl Iterator<Item = usize>, radius: f64) -> Self {
        let mut grid = PointGrid { radius, points, cells: BTreeMap::new() };
        for i in ids {
            let key = grid.key(&points[i].xyz);
            grid.cells.entry(key).or_default().push(i);
        }
        grid
    }

    fn key(&self, x: &Vector3<f64>) -> [i64; 3] {
        [(x.x / self.radius).floor() as i64, (x.y / self.radius).floor() as i64, (x.z / self.radius).floor() as i64]
    }

    /// The points within the radius of `x`, with their distances.
    fn within(&self, x: &Vector3<f64>) -> impl Iterator<Item = (usize, f64)> + '_ {
        let c = self.key(x);
        let x = *x;
        (0..27)
            .filter_map(move |d| self.cells.get(&[c[0] + d / 9 - 1, c[1] + (d / 3) % 3 - 1, c[2] + d % 3 - 1]))
            .flatten()
            .map(move |&j| (j, (self.points[j].xyz - x).norm()))
            .filter(|&(_, distance)| distance <= self.radius)
    }

    /// The number of occupied cubes: disjoint regions of the radius' size.
    fn regions(&self) -> usize {
        self.cells.len()
    }
}

/// Per old point, the unit normal of the surface around it, facing the views that
/// observe it: the direction of least spread of its nearest neighbours (the 30 nearest
/// within 10 % of the scene scale; None with fewer than 10). Fewer neighbours fit the
/// triangulation noise: on the synthetic street, the 10 nearest gave facade normals
/// 15 deg off (median, 47 deg at the 90th percentile), the 30 nearest 4 deg (8 deg).
fn surface_normals(bundle: &MapBundle, tracks: &[Vec<(usize, usize, usize)>], scale: f64) -> Vec<Option<Vector3<f64>>> {
    let grid = PointGrid::new(&bundle.points, 0..bundle.points.len(), 0.1 * scale);
    bundle
        .points
        .par_iter()
        .enumerate()
        .map(|(i, p)| {
            let mut near: Vec<(f64, usize)> = grid.within(&p.xyz).map(|(j, distance)| (distance, j)).collect();
            near.sort_by(|a, b| a.0.total_cmp(&b.0));
            near.truncate(30);
            if near.len() < 10 {
                return None;
            }
            let mean = near.iter().map(|&(_, j)| bundle.points[j].xyz).sum::<Vector3<f64>>() / near.len() as f64;
            let covariance = near.iter().map(|&(_, j)| (bundle.points[j].xyz - mean) * (bundle.points[j].xyz - mean).transpose()).sum::<nalgebra::Matrix3<f64>>();
            let eigen = covariance.symmetric_eigen();
            let k = eigen.eigenvalues.imin();
            let mut normal: Vector3<f64> = eigen.eigenvectors.column(k).into_owned();
            // Facing the cameras that saw it.
            let towards: Vector3<f64> = tracks[i].iter().filter_map(|&(im, _, _)| bundle.images[im].pose.map(|pose| (pose.center() - p.xyz).normalize())).sum();
            if normal.dot(&towards) < 0.0 {
                normal = -normal;
            }
            Some(normal)
        })
        .collect()
}

/// P(X >= k) for X ~ Binomial(n, p), summed in log space (exact; n is at most a few thousand).
fn binomial_upper_tail(n: usize, k: usize, p: f64) -> f64 {
    if k == 0 {
        return 1.0;
    }
    if k > n || p <= 0.0 {
        return 0.0;
    }
    if p >= 1.0 {
        return 1.0;
    }
    let (lp, lq) = (p.ln(), (1.0 - p).ln());
    // log C(n, j) by the running product, from j = 0.
    let mut log_choose = 0.0;
    let mut terms = Vec::with_capacity(n - k + 1);
    for j in 0..=n {
        if j > 0 {
            log_choose += ((n - j + 1) as f64).ln() - (j as f64).ln();
        }
        if j >= k {
            terms.push(log_choose + j as f64 * lp + (n - j) as f64 * lq);
        }
    }
    let top = terms.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    (top + terms.iter().map(|t| (t - top).exp()).sum::<f64>().ln()).exp().min(1.0)
}

/// Which parts of `old` the new images of `new` look at but no longer see. Both maps
/// must be in one frame: the poses of the images they share must agree.
pub fn scene_changes(old: &MapBundle, new: &MapBundle, settings: &ChangeSettings) -> Result<ChangeReport> {
    let scale = old.scene_scale();
    let old_names: BTreeMap<&str, usize> = old.images.iter().enumerate().map(|(i, im)| (im.name.as_str(), i)).collect();
    let mut shared_images = 0;
    for im in &new.images {
        let (Some(&i), Some(pose)) = (old_names.get(im.name.as_str()), im.pose) else { continue };
        let Some(was) = old.images[i].pose else { continue };
        shared_images += 1;
        let (moved, turned) = ((pose.center() - was.center()).norm(), pose.rotation_error_deg(&was));
        if moved > 0.01 * scale || turned > 0.5 {
            return Err(Error::Invalid(format!(
                "the two maps are not in one frame: {} is {moved:.3} (map units) and {turned:.2} deg from where the old map has it; update the old map (mapper update), or align the new one to the old one's poses (mapper export-poses OLD, then mapper align NEW --poses)",
                im.name
            )));
        }
    }
    let new_views: Vec<usize> = (0..new.images.len()).filter(|&j| new.images[j].pose.is_some() && !old_names.contains_key(new.images[j].name.as_str())).collect();
    if new_views.is_empty() {
        return Err(Error::Invalid("the new map has no registered image that the old one lacks: nothing to compare the old map with".into()));
    }
    // Extractors by name: index in the old map -> index in the new one.
    let extractor_in_new: Vec<Option<usize>> = old.extractors.iter().map(|e| new.extractors.iter().position(|n| n.name == e.name && n.descriptor_space == e.descriptor_space)).collect();
    if extractor_in_new.iter().all(Option::is_none) {
        return Err(Error::Invalid("the two maps share no local feature extractor (same name and descriptor space): their keypoints cannot be compared".into()));
    }

    // Per old point: its observations (image, extractor, keypoint).
    let mut tracks: Vec<Vec<(usize, usize, usize)>> = vec![Vec::new(); old.points.len()];
    for o in &old.observations {
        tracks[o.point_id as usize].push((o.image as usize, o.extractor as usize, o.keypoint as usize));
    }

    // Per new view: the search radius, and what could hide a point from it.
    struct View<'a> {
        pose: crate::geometry::Pose,
        camera: &'a crate::camera::Camera,
        radius: f64,
        /// By pixel: the new map's points this view observes and the old map's points in
        /// its image, with their depths in `occluder_depths`.
        occluders: PixelGrid,
        occluder_depths: Vec<f64>,
    }
    let views: Vec<View> = new_views
        .iter()
        .map(|&j| {
            let im = &new.images[j];
            let pose = im.pose.expect("registered");
            let camera = &new.cameras[&im.camera_id];
            let radius = (settings.search_radius_fraction * ((camera.width as f64).powi(2) + (camera.height as f64).powi(2)).sqrt()).max(2.0);
            let (mut occluder_xy, mut occluder_depths) = (Vec::new(), Vec::new());
            for f in &new.features[j] {
                for (k, &p) in f.point_ids.iter().enumerate() {
                    if let (Some(point), Some(kp)) = (usize::try_from(p).ok().and_then(|p| new.points.get(p)), f.features.keypoints.get(k)) {
                        occluder_xy.push((kp.x, kp.y));
                        occluder_depths.push(pose.transform(&point.xyz).z);
                    }
                }
            }
            // The old map's points in front hide too (a tree the new map did not triangulate).
            for point in &old.points {
                let cam = pose.transform(&point.xyz);
                if let Some(px) = camera.project(&cam) {
                    if px.x >= 0.0 && px.y >= 0.0 && px.x < camera.width as f64 && px.y < camera.height as f64 {
                        occluder_xy.push((px.x as f32, px.y as f32));
                        occluder_depths.push(cam.z);
                    }
                }
            }
            let occluder_radius = settings.occluder_radius_factor * radius;
            View { pose, camera, radius, occluders: PixelGrid::new(occluder_xy.into_iter(), occluder_radius), occluder_depths }
        })
        .collect();

    let normals = surface_normals(old, &tracks, scale);
    // A dynamic class counts as moving only where the map's calibration says so (as for
    // SCC): espnet calls much of Herz-Jesus's facade "person", and those points are
    // static, multi-view points of the map.
    let rules = crate::localization::rules::SemanticRules::for_map(&old.labels, &old.network_calibration, Default::default(), &crate::localization::LocalizerConfig::default());
    let moving = |label: u8| rules.removes_dynamic(label);
    let cos_max_angle = settings.max_view_angle_deg.to_radians().cos();
    let cos_max_incidence = settings.max_incidence_deg.to_radians().cos();
    // 1. Per new view and extractor, the points it expects: their projection and the
    //    descriptor of the old observation whose ray is nearest to the new view's.
    let expectations: Vec<Vec<Expectation>> = old
        .points
        .par_iter()
        .enumerate()
        .map(|(p, point)| {
            let mut out = Vec::new();
            if moving(point.label) {
                return out;
            }
            for (v, view) in views.iter().enumerate() {
                let cam = view.pose.transform(&point.xyz);
                let Some(px) = view.camera.project(&cam) else { continue };
                let (w, h) = (view.camera.width as f64, view.camera.height as f64);
                let margin = settings.border_fraction * w.max(h);
                if px.x < margin || px.y < margin || px.x > w - 1.0 - margin || px.y > h - 1.0 - margin {
                    continue;
                }
                let ray_new: Vector3<f64> = point.xyz - view.pose.center();
                if normals[p].is_some_and(|n| n.dot(&ray_new) > -cos_max_incidence * ray_new.norm()) {
                    continue;
                }
                if view.occluders.any_within(px.x, px.y, |q| view.occluder_depths[q] < settings.occluder_depth_ratio * cam.z) {
                    continue;
                }
                // Per extractor, the comparable old observation nearest in direction.
                let mut best: BTreeMap<usize, (f64, usize, usize, usize)> = BTreeMap::new();
                for &(i, e, k) in &tracks[p] {
                    let (Some(pose), Some(ne)) = (old.images[i].pose, extractor_in_new[e]) else { continue };
                    let ray_old = point.xyz - pose.center();
                    let cos = ray_new.dot(&ray_old) / (ray_new.norm() * ray_old.norm()).max(1e-300);
                    // Image sizes new / old: 1/d across the tilt, cos(incidence)/d along it.
                    let across = ray_old.norm() / ray_new.norm().max(1e-12);
                    let along = normals[p].map_or(across, |n| across * n.dot(&ray_new).abs() / ray_new.norm() * ray_old.norm() / n.dot(&ray_old).abs().max(1e-12));
                    let similar_size = [across, along].iter().all(|&r| r <= settings.max_scale_change && r >= 1.0 / settings.max_scale_change);
                    if cos >= cos_max_angle && similar_size && best.get(&ne).is_none_or(|b| cos > b.0) {
                        best.insert(ne, (cos, i, e, k));
                    }
                }
                let pair_image = best.values().max_by(|a, b| a.0.total_cmp(&b.0)).map(|b| b.1);
                for (ne, (_, i, e, k)) in best {
                    out.push(Expectation { point: p, view: v, extractor: ne, old_image: i, old_extractor: e, keypoint: k, x: px.x, y: px.y, pair_image: pair_image.unwrap_or(i) });
                }
            }
            out
        })
        .collect();
    let points_dynamic = old.points.iter().filter(|p| moving(p.label)).count();

    // 2. Per (view, extractor), every expected descriptor against all the view's keypoints:
    //    the point is seen when its nearest neighbour is at its projection.
    let mut groups: BTreeMap<(usize, usize), Vec<&Expectation>> = BTreeMap::new();
    for x in expectations.iter().flatten() {
        groups.entry((x.view, x.extractor)).or_default().push(x);
    }
    let found: Vec<(usize, usize, usize, bool)> = groups
        .par_iter()
        .flat_map_iter(|(&(v, ne), list)| {
            let set = &new.features[new_views[v]][ne].features;
            let dim = set.dim;
            let mut queries = Vec::with_capacity(list.len() * dim);
            let mut usable = Vec::with_capacity(list.len());
            for x in list {
                let old_set = &old.features[x.old_image][x.old_extractor].features;
                if old_set.dim == dim && x.keypoint < old_set.len() {
                    queries.extend_from_slice(old_set.descriptor(x.keypoint));
                    usable.push(*x);
                }
            }
            let nearest = crate::matching::nearest_neighbours(&queries, &set.descriptors, dim);
            let r2 = views[v].radius * views[v].radius;
            usable
                .into_iter()
                .zip(nearest)
                .map(move |(x, (q, _))| {
                    let kp = &set.keypoints[q as usize];
                    (x.point, x.view, x.pair_image, (kp.x as f64 - x.x).powi(2) + (kp.y as f64 - x.y).powi(2) <= r2)
                })
                .collect::<Vec<_>>()
        })
        .collect();
    // One trial per (point, new view): seen when any extractor's nearest neighbour is at
    // the projection; its pair is the old view the point was looked up from.
    let mut trials: BTreeMap<(usize, usize), (usize, bool)> = BTreeMap::new();
    for (p, v, i, seen) in found {
        let t = trials.entry((p, v)).or_insert((i, false));
        t.1 |= seen;
    }
    let mut fates = vec![PointFate::NotCovered; old.points.len()];
    for (&(p, _), &(_, seen)) in &trials {
        if seen {
            fates[p] = PointFate::Kept;
        } else if fates[p] == PointFate::NotCovered {
            fates[p] = PointFate::Vanished;
        }
    }

    // 3. Neighbourhoods of the scene: the asked points within a radius of each asked
    //    point. How often a trial misses depends on the pair of views (how alike they see
    //    the scene) as much as on the scene, so a neighbourhood is judged against the miss
    //    rate of its own pairs elsewhere (leaving it out, so that a change does not raise
    //    its own baseline). Balls rather than fixed cells: a sparse map (few points per
    //    facade) still fills one, and an edge between two facades splits none.
    let radius = settings.neighbourhood_fraction * scale;
    let asked: Vec<usize> = (0..old.points.len()).filter(|&p| fates[p] != PointFate::NotCovered).collect();
    let grid = PointGrid::new(&old.points, asked.iter().copied(), radius);
    let neighbours = |p: usize| -> Vec<usize> { grid.within(&old.points[p].xyz).map(|(q, _)| q).collect() };
    let mut point_trials: Vec<Vec<((usize, usize), bool)>> = vec![Vec::new(); old.points.len()];
    let mut per_pair: BTreeMap<(usize, usize), (usize, usize)> = BTreeMap::new();
    for (&(p, v), &(i, seen)) in &trials {
        point_trials[p].push(((i, v), seen));
        let t = per_pair.entry((i, v)).or_default();
        t.0 += 1;
        t.1 += (!seen) as usize;
    }
    // Per judged neighbourhood (by its centre): trials with a baseline, misses, expected miss rate.
    let judged: Vec<(usize, usize, usize, f64)> = asked
        .par_iter()
        .filter_map(|&p| {
            let count = |points: Vec<usize>| {
                let mut counts: BTreeMap<(usize, usize), (usize, usize)> = BTreeMap::new();
                for q in points {
                    for &(pair, seen) in &point_trials[q] {
                        let t = counts.entry(pair).or_default();
                        t.0 += 1;
                        t.1 += (!seen) as usize;
                    }
                }
                counts
            };
            let (mut n, mut misses, mut expected) = (0, 0, 0.0);
            for (pair, (local_n, local_misses)) in count(neighbours(p)) {
                let (pair_n, pair_misses) = per_pair[&pair];
                if pair_n - local_n >= settings.min_points {
                    n += local_n;
                    misses += local_misses;
                    expected += (pair_misses - local_misses) as f64 / (pair_n - local_n) as f64 * local_n as f64;
                }
            }
            (n >= settings.min_points).then(|| (p, n, misses, expected / n as f64))
        })
        .collect();
    let (all_trials, all_misses) = per_pair.values().fold((0, 0), |a, t| (a.0 + t.0, a.1 + t.1));
    let baseline = all_misses as f64 / all_trials.max(1) as f64;
    // Overlapping balls are not independent tests: correct for the number of disjoint
    // regions of that size the asked points fill.
    let per_test_significance = settings.significance / grid.regions().max(1) as f64;
    // A binomial at the neighbourhood's mean expected rate is wider than the sum of its
    // pairs' trials (a Poisson binomial), so the test errs on the side of no change.
    let marked: BTreeSet<usize> = judged
        .iter()
        .filter(|&&(_, n, misses, expected)| misses as f64 / n as f64 >= expected + 0.5 * (1.0 - expected) && binomial_upper_tail(n, misses, expected) < per_test_significance)
        .map(|&(p, ..)| p)
        .collect();

    // Changed areas: the centres of changed neighbourhoods, linked within the radius.
    let mut area_of_point: Vec<Option<usize>> = vec![None; old.points.len()];
    let mut next = 0;
    for &start in &marked {
        if area_of_point[start].is_some() {
            continue;
        }
        area_of_point[start] = Some(next);
        let mut stack = vec![start];
        while let Some(p) = stack.pop() {
            for q in neighbours(p) {
                if marked.contains(&q) && area_of_point[q].is_none() {
                    area_of_point[q] = Some(next);
                    stack.push(q);
                }
            }
        }
        next += 1;
    }

    // Views: their points' fates, and the areas they observe.
    // Per old view: its points, how many were asked, how many vanished, its points per area.
    type ViewCounts = (BTreeSet<usize>, usize, usize, BTreeMap<usize, usize>);
    let mut per_view: Vec<ViewCounts> = vec![(BTreeSet::new(), 0, 0, BTreeMap::new()); old.images.len()];
    for o in &old.observations {
        let v = &mut per_view[o.image as usize];
        if !v.0.insert(o.point_id as usize) {
            continue;
        }
        match fates[o.point_id as usize] {
            PointFate::NotCovered => {}
            fate => {
                v.1 += 1;
                v.2 += (fate == PointFate::Vanished) as usize;
            }
        }
        if let Some(a) = area_of_point[o.point_id as usize] {
            *v.3.entry(a).or_default() += 1;
        }
    }
    let view_changes: Vec<ViewChange> = old
        .images
        .iter()
        .zip(&per_view)
        .map(|(im, (points, expected, vanished, areas))| {
            let areas: Vec<usize> = areas.iter().filter(|(_, &n)| n >= settings.min_points).map(|(&a, _)| a).collect();
            ViewChange {
                name: im.name.clone(),
                points: points.len(),
                expected: *expected,
                vanished: *vanished,
                vanished_fraction: (*expected >= settings.min_points).then(|| *vanished as f64 / *expected as f64),
                changed: !areas.is_empty(),
                areas,
            }
        })
        .collect();

    let mut members_of_area: Vec<Vec<usize>> = vec![Vec::new(); next];
    for (p, a) in area_of_point.iter().enumerate() {
        if let Some(a) = *a {
            members_of_area[a].push(p);
        }
    }
    let areas: Vec<ChangedArea> = members_of_area
        .into_iter()
        .enumerate()
        .map(|(a, members)| {
            let vanished: Vec<&Vector3<f64>> = members.iter().filter(|&&p| fates[p] == PointFate::Vanished).map(|&p| &old.points[p].xyz).collect();
            let mut min = [f64::INFINITY; 3];
            let mut max = [f64::NEG_INFINITY; 3];
            let mut sum = Vector3::zeros();
            for x in &vanished {
                for k in 0..3 {
                    min[k] = min[k].min(x[k]);
                    max[k] = max[k].max(x[k]);
                }
                sum += **x;
            }
            let centroid = sum / vanished.len().max(1) as f64;
            ChangedArea {
                id: a,
                min,
                max,
                centroid: [centroid.x, centroid.y, centroid.z],
                expected: members.len(),
                vanished: vanished.len(),
                vanished_fraction: vanished.len() as f64 / members.len().max(1) as f64,
                views: view_changes.iter().filter(|v| v.areas.contains(&a)).map(|v| v.name.clone()).collect(),
                point_ids: members,
            }
        })
        .collect();

    Ok(ChangeReport {
        new_views: new_views.iter().map(|&j| new.images[j].name.clone()).collect(),
        shared_images,
        points: old.points.len(),
        points_expected: fates.iter().filter(|f| **f != PointFate::NotCovered).count(),
        points_vanished: fates.iter().filter(|f| **f == PointFate::Vanished).count(),
        points_dynamic,
        baseline_vanished_fraction: baseline,
        neighbourhood_radius: radius,
        neighbourhoods_judged: judged.len(),
        areas,
        views: view_changes,
        settings: settings.clone(),
        fates,
    })
}

#[cfg(test)]
mod tests {
    use super::binomial_upper_tail;

    #[test]
    fn the_binomial_tail_matches_direct_sums() {
        // n = 10, p = 0.3: P(X >= 7) = 0.0105920784 (direct sum of the pmf).
        assert!((binomial_upper_tail(10, 7, 0.3) - 0.010_592_078_4).abs() < 1e-9);
        assert_eq!(binomial_upper_tail(10, 0, 0.3), 1.0);
        assert_eq!(binomial_upper_tail(10, 11, 0.3), 0.0);
        // Large n does not underflow to garbage: P(X >= 600 | 1000, 0.5) is about 1.4e-10.
        let t = binomial_upper_tail(1000, 600, 0.5);
        assert!(t > 1e-11 && t < 1e-9, "{t}");
    }
}
