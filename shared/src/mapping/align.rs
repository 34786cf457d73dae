//! Bringing a map into a surveyed frame (`mapper align`). The map's frame is arbitrary
//! after SfM; surveyors know some cameras (their poses) or some ground control points
//! (3D points with their pixel observations in map images). A robust 7-DoF similarity
//! from the map's frame to the survey's is fitted on those references (RANSAC over
//! minimal triples, then least squares on the inliers: [`estimate_similarity`]) and
//! applied to every pose and point of the map.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use nalgebra::Vector3;

use crate::bundle::{AlignmentRecord, AlignmentReference, AlignmentResidual, LineageEntry, LineageOperation, MapBundle};
use crate::estimators::{estimate_similarity, RansacOptions};
use crate::geometry::{triangulate, Pose, Similarity};
use crate::georeference::GeodeticPoint;
use crate::{Error, Result};

/// Fewer references than this cannot fix a similarity (3 points not on a line).
pub const MIN_ALIGNMENT_REFERENCES: usize = 3;
/// RANSAC's inlier distance by default, as a fraction of the references' extent (the
/// bounding-box diagonal of their surveyed positions), so that it follows the survey's
/// units and size.
pub const DEFAULT_INLIER_FRACTION: f64 = 0.02;

/// One pixel observation of a ground control point, in the toolkit's pixel convention
/// (the centre of the top-left pixel at 0,0: integer pixel indices as image viewers show them).
#[derive(Clone, Debug, PartialEq)]
pub struct ControlObservation {
    pub point: String,
    pub image: String,
    pub x: f64,
    pub y: f64,
}

/// Reads surveyed control points: `name x y z` per line, `#` comments.
pub fn read_control_points(path: &Path) -> Result<BTreeMap<String, Vector3<f64>>> {
    let mut out = BTreeMap::new();
    for (lineno, fields) in crate::files::read_records(path)? {
        let bad = |why: &str| Error::Invalid(format!("{}:{lineno}: {why} (expected `name x y z`)", path.display()));
        if fields.len() != 4 {
            return Err(bad(&format!("{} fields", fields.len())));
        }
        let v = parse_numbers(&fields[1..]).ok_or_else(|| bad("a coordinate is not a finite number"))?;
        if out.insert(fields[0].clone(), Vector3::new(v[0], v[1], v[2])).is_some() {
            return Err(bad(&format!("control point {} is listed twice", fields[0])));
        }
    }
    Ok(out)
}

/// Reads control point observations: `point image x y` per line, `#` comments.
pub fn read_control_observations(path: &Path) -> Result<Vec<ControlObservation>> {
    let mut out = Vec::new();
    for (lineno, fields) in crate::files::read_records(path)? {
        let bad = |why: &str| Error::Invalid(format!("{}:{lineno}: {why} (expected `point image x y`, pixels)", path.display()));
        if fields.len() != 4 {
            return Err(bad(&format!("{} fields", fields.len())));
        }
        let v = parse_numbers(&fields[2..]).ok_or_else(|| bad("a pixel coordinate is not a finite number"))?;
        out.push(ControlObservation { point: fields[0].clone(), image: fields[1].clone(), x: v[0], y: v[1] });
    }
    Ok(out)
}

fn parse_numbers(fields: &[String]) -> Option<Vec<f64>> {
    fields.iter().map(|f| f.parse::<f64>().ok().filter(|v| v.is_finite())).collect()
}

/// Named positions known in both frames: the map's (`from`) and the survey's (`to`).
#[derive(Clone, Debug, Default)]
pub struct AlignmentReferences {
    pub kind: AlignmentReference,
    pub files: Vec<PathBuf>,
    pub names: Vec<String>,
    pub from: Vec<Vector3<f64>>,
    pub to: Vec<Vector3<f64>>,
    /// References that could not be used, with the reason.
    pub unusable: Vec<String>,
}

/// The centres of the map's registered images that `surveyed` names.
pub fn camera_references(bundle: &MapBundle, surveyed: &BTreeMap<String, Pose>, file: &Path) -> AlignmentReferences {
    let mut refs = AlignmentReferences { kind: AlignmentReference::Cameras, files: vec![file.to_path_buf()], ..Default::default() };
    let in_map: BTreeMap<&str, Option<Pose>> = bundle.images.iter().map(|im| (im.name.as_str(), im.pose)).collect();
    for (name, pose) in surveyed {
        match in_map.get(name.as_str()) {
            Some(Some(map_pose)) => {
                refs.names.push(name.clone());
                refs.from.push(map_pose.center());
                refs.to.push(pose.center());
            }
            Some(None) => refs.unusable.push(format!("{name}: not registered in the map")),
            None => refs.unusable.push(format!("{name}: not an image of the map")),
        }
    }
    refs
}

/// The map photos' GPS fixes as alignment references, with what an alignment on them
/// records and uses ([`gps_references`]).
pub struct GpsReferences {
    pub refs: AlignmentReferences,
    /// The fixes' mean position, the origin of their east-north-up frame: the map's
    /// geodetic origin once aligned. `None` without a usable fix.
    pub origin: Option<GeodeticPoint>,
    /// RANSAC's inlier distance (metres) when none is given: three times the median
    /// accuracy the used fixes report, else three times a phone's usual 5 m.
    pub inlier_threshold: f64,
}

/// The map photos' EXIF GPS fixes as references: each registered image's camera centre
/// against its fix, in the east-north-up frame at the fixes' mean position. `photos`
/// gives each image's file (by name; an image without one, or whose file has no fix, is
/// listed as unusable). Fixes with an altitude are used in 3D; when some photos lack
/// one, only those with one are used, and when none has one the fixes lie on the
/// ellipsoid's tangent plane.
pub fn gps_references(bundle: &MapBundle, photos: &BTreeMap<String, PathBuf>, folder: &Path) -> GpsReferences {
    let mut refs = AlignmentReferences { kind: AlignmentReference::GpsFixes, files: vec![folder.to_path_buf()], ..Default::default() };
    let mut fixes = Vec::new();
    for im in &bundle.images {
        let Some(pose) = im.pose else {
            refs.unusable.push(format!("{}: not registered in the map", im.name));
            continue;
        };
        match photos.get(&im.name).map(|path| (path, crate::georeference::exif_gps(path))) {
            Some((_, Some(fix))) => fixes.push((im.name.clone(), pose.center(), fix)),
            Some((path, None)) => refs.unusable.push(format!("{}: no GPS fix in the EXIF of {}", im.name, path.display())),
            None => refs.unusable.push(format!("{}: no photo of it in {}", im.name, folder.display())),
        }
    }
    let with_altitude = fixes.iter().filter(|(_, _, f)| f.has_altitude).count();
    if with_altitude > 0 && with_altitude < fixes.len() {
        for (name, _, _) in fixes.iter().filter(|(_, _, f)| !f.has_altitude) {
            refs.unusable.push(format!("{name}: its GPS fix has no altitude, where others have one"));
        }
        fixes.retain(|(_, _, f)| f.has_altitude);
    }
    let mut errors: Vec<f64> = fixes.iter().filter_map(|(_, _, f)| f.horizontal_error_m).filter(|e| *e > 0.0).collect();
    errors.sort_by(f64::total_cmp);
    let inlier_threshold = 3.0 * errors.get(errors.len() / 2).copied().unwrap_or(5.0);
    if fixes.is_empty() {
        return GpsReferences { refs, origin: None, inlier_threshold };
    }
    let n = fixes.len() as f64;
    let mean = |value: fn(&GeodeticPoint) -> f64| fixes.iter().map(|(_, _, f)| value(&f.position)).sum::<f64>() / n;
    let origin = GeodeticPoint { latitude_deg: mean(|p| p.latitude_deg), longitude_deg: mean(|p| p.longitude_deg), altitude_m: mean(|p| p.altitude_m) };
    for (name, centre, fix) in fixes {
        let [e, nth, u] = fix.position.enu_from(&origin);
        refs.names.push(name);
        refs.from.push(centre);
        refs.to.push(Vector3::new(e, nth, u));
    }
    GpsReferences { refs, origin: Some(origin), inlier_threshold }
}

/// The control points triangulated in the map from their observations in registered
/// images (at least two each).
pub fn control_point_references(bundle: &MapBundle, points: &BTreeMap<String, Vector3<f64>>, observations: &[ControlObservation], files: &[PathBuf]) -> AlignmentReferences {
    let mut refs = AlignmentReferences { kind: AlignmentReference::ControlPoints, files: files.to_vec(), ..Default::default() };
    let images: BTreeMap<&str, &crate::bundle::MapImage> = bundle.images.iter().map(|im| (im.name.as_str(), im)).collect();
    let mut views: BTreeMap<&str, Vec<(Pose, nalgebra::Vector2<f64>)>> = BTreeMap::new();
    let mut problems: BTreeMap<&str, Vec<String>> = BTreeMap::new();
    for o in observations {
        let image = match images.get(o.image.as_str()) {
            Some(im) => im,
            None => {
                problems.entry(&o.point).or_default().push(format!("{} is not an image of the map", o.image));
                continue;
            }
        };
        match (image.pose, bundle.cameras.get(&image.camera_id)) {
            (Some(pose), Some(camera)) => views.entry(&o.point).or_default().push((pose, camera.unproject(o.x, o.y))),
            _ => problems.entry(&o.point).or_default().push(format!("{} is not registered in the map", o.image)),
        }
    }
    let observed: BTreeSet<&str> = observations.iter().map(|o| o.point.as_str()).collect();
    for name in observed.iter().filter(|n| !points.contains_key(**n)) {
        refs.unusable.push(format!("{name}: observed but not in the control points file"));
    }
    for (name, surveyed) in points {
        let seen = views.get(name.as_str()).map(Vec::as_slice).unwrap_or(&[]);
        let why = problems.get(name.as_str()).map(|p| format!(" ({})", p.join("; "))).unwrap_or_default();
        if seen.len() < 2 {
            refs.unusable.push(format!("{name}: observed in {} registered images, needs 2{why}", seen.len()));
            continue;
        }
        match triangulate(seen) {
            Some(p) => {
                refs.names.push(name.clone());
                refs.from.push(p);
                refs.to.push(*surveyed);
            }
            None => refs.unusable.push(format!("{name}: its observations do not meet in front of the cameras")),
        }
    }
    refs
}

/// A fitted alignment: the similarity and what the bundle records of it.
#[derive(Clone, Debug)]
pub struct Alignment {
    pub similarity: Similarity,
    pub record: AlignmentRecord,
}

/// The bounding-box diagonal of `points`.
fn extent(points: &[Vector3<f64>]) -> f64 {
    let Some(first) = points.first() else { return 0.0 };
    let (lo, hi) = points.iter().fold((*first, *first), |(lo, hi), p| (lo.inf(p), hi.sup(p)));
    (hi - lo).norm()
}

/// The robust similarity from the map to the survey on `refs`, with inliers within
/// `inlier_threshold` (target units; default [`DEFAULT_INLIER_FRACTION`] of the
/// references' extent). Refused with fewer than [`MIN_ALIGNMENT_REFERENCES`] usable
/// references or inliers, or references on a line. `geodetic_origin`: the survey's frame
/// is the east-north-up frame at that WGS84 point, recorded so that the aligned map is
/// georeferenced.
pub fn fit_alignment(refs: &AlignmentReferences, inlier_threshold: Option<f64>, geodetic_origin: Option<crate::georeference::GeodeticPoint>) -> Result<Alignment> {
    let unusable = if refs.unusable.is_empty() { String::new() } else { format!("; not usable: {}", refs.unusable.join(", ")) };
    if refs.names.len() < MIN_ALIGNMENT_REFERENCES {
        return Err(Error::Invalid(format!(
            "an alignment needs at least {MIN_ALIGNMENT_REFERENCES} {} known in both the map and the survey, but only {} are usable{unusable}",
            refs.kind,
            refs.names.len()
        )));
    }
    let reference_extent = extent(&refs.to);
    let threshold = inlier_threshold.unwrap_or(DEFAULT_INLIER_FRACTION * reference_extent);
    if !(threshold > 0.0 && threshold.is_finite()) {
        return Err(Error::Invalid(format!("the {} all lie at one surveyed position; an alignment needs them spread out", refs.kind)));
    }
    let opts = RansacOptions { max_error_px: threshold, ..Default::default() };
    let report = estimate_similarity(&refs.from, &refs.to, &opts).ok_or_else(|| {
        Error::Invalid(format!("the {} {} lie on a line (or at one point) in the map or the survey: a similarity needs 3 not on a line", refs.names.len(), refs.kind))
    })?;
    if report.num_inliers < MIN_ALIGNMENT_REFERENCES {
        return Err(Error::Invalid(format!(
            "no similarity brings {MIN_ALIGNMENT_REFERENCES} of the {} {} within {threshold:.4} of their surveyed positions (best: {}); check the names and units, or pass a larger --max-error",
            refs.names.len(),
            refs.kind,
            report.num_inliers
        )));
    }
    let sim = report.model;
    let residuals = refs
        .names
        .iter()
        .zip(refs.from.iter().zip(&refs.to))
        .zip(&report.inliers)
        .map(|((name, (f, t)), &inlier)| AlignmentResidual { name: name.clone(), residual: (sim.apply(f) - t).norm(), inlier })
        .collect();
    let q = sim.rotation.quaternion();
    let record = AlignmentRecord {
        reference: refs.kind,
        files: refs.files.clone(),
        scale: sim.scale,
        rotation: [q.w, q.i, q.j, q.k],
        translation: [sim.translation.x, sim.translation.y, sim.translation.z],
        inlier_threshold: threshold,
        reference_extent,
        residuals,
        geodetic_origin,
    };
    Ok(Alignment { similarity: sim, record })
}

/// The map moved by the alignment: every pose and point in the survey's frame (pixel
/// quantities, labels and descriptors unchanged), with the step in its lineage.
pub fn apply_alignment(bundle: &MapBundle, alignment: &Alignment, parent_sha256: String) -> MapBundle {
    let sim = &alignment.similarity;
    let mut out = bundle.clone();
    for im in &mut out.images {
        im.pose = im.pose.map(|p| sim.transform_pose(&p));
    }
    for p in &mut out.points {
        p.xyz = sim.apply(&p.xyz);
    }
    let mut step = LineageEntry::now(LineageOperation::Align, Some(parent_sha256));
    step.alignment = Some(alignment.record.clone());
    out.lineage.push(step);
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::UnitQuaternion;

    fn refs(from: Vec<Vector3<f64>>, sim: &Similarity) -> AlignmentReferences {
        let to = from.iter().map(|p| sim.apply(p)).collect();
        AlignmentReferences { kind: AlignmentReference::Cameras, names: (0..from.len()).map(|k| format!("c{k}")).collect(), from, to, ..Default::default() }
    }

    #[test]
    fn the_threshold_follows_the_survey_and_a_wrong_reference_is_an_outlier() {
        let sim = Similarity { scale: 12.0, rotation: UnitQuaternion::from_euler_angles(0.1, 0.2, -1.3), translation: Vector3::new(500.0, 300.0, 20.0) };
        let from = vec![Vector3::new(0.0, 0.0, 0.0), Vector3::new(1.0, 0.1, 0.0), Vector3::new(2.0, 0.5, 0.1), Vector3::new(0.5, 1.5, 0.2), Vector3::new(1.5, 2.0, -0.1)];
        let mut r = refs(from, &sim);
        r.to[4] += Vector3::new(3.0, 0.0, 0.0);
        let a = fit_alignment(&r, None, None).unwrap();
        assert!((a.record.inlier_threshold - DEFAULT_INLIER_FRACTION * extent(&r.to)).abs() < 1e-12);
        assert_eq!(a.record.residuals.iter().map(|x| x.inlier).collect::<Vec<_>>(), [true, true, true, true, false]);
        assert!((a.record.residuals[4].residual - 3.0).abs() < 1e-6);
        assert!((a.similarity.scale - 12.0).abs() < 1e-9);
    }

    #[test]
    fn too_few_or_collinear_references_are_refused() {
        let sim = Similarity { scale: 1.0, rotation: UnitQuaternion::identity(), translation: Vector3::zeros() };
        let e = fit_alignment(&refs(vec![Vector3::zeros(), Vector3::x()], &sim), None, None).unwrap_err().to_string();
        assert!(e.contains("at least 3") && e.contains("only 2"), "{e}");
        let line = (0..5).map(|k| Vector3::new(k as f64, 0.0, 0.0)).collect();
        let e = fit_alignment(&refs(line, &sim), None, None).unwrap_err().to_string();
        assert!(e.contains("on a line"), "{e}");
    }

    #[test]
    fn control_point_files_are_parsed_and_bad_lines_named() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("gcp.txt");
        std::fs::write(&p, "# name x y z\nA 1 2 3\nB 4 5 6.5\n").unwrap();
        let points = read_control_points(&p).unwrap();
        assert_eq!(points["B"], Vector3::new(4.0, 5.0, 6.5));
        std::fs::write(&p, "A 1 2\n").unwrap();
        assert!(read_control_points(&p).unwrap_err().to_string().contains("gcp.txt:1: 3 fields"));
        std::fs::write(&p, "A 1 2 3\nA 1 2 3\n").unwrap();
        assert!(read_control_points(&p).unwrap_err().to_string().contains("listed twice"));
        let o = dir.path().join("obs.txt");
        std::fs::write(&o, "A img1.jpg 10.5 20\nA img2.jpg nan 3\n").unwrap();
        assert!(read_control_observations(&o).unwrap_err().to_string().contains("obs.txt:2"));
    }
}
