//! `mapper align` and `mapper build --from-colmap` on the synthetic scene: a map at the
//! scene's true poses, a "survey" that is the same scene moved by a known similarity, and
//! the map brought into it from 5 surveyed cameras or from ground control points seen in
//! the images; the map placed on the Earth (`--geodetic-origin`, and `--exif-gps` from
//! its photos' GPS fixes); and a map rebuilt from the COLMAP model another map exported.

mod common;
use common::*;

use nalgebra::{UnitQuaternion, Vector3};
use shared::bundle::{LineageOperation, MapBundle};
use shared::geometry::{format_pose_line, read_poses, Similarity};

/// A map of the synthetic street at its true poses (model-free features), in `dir`.
fn synthetic_map(dir: &std::path::Path) -> (std::path::PathBuf, std::path::PathBuf) {
    let scene = dir.join("scene");
    synthetic_scene(&scene, &["--seed", "7", "--no-depth-preview"]);
    let out = dir.join("map.db");
    let o = run(
        "mapper",
        &[
            "build", "--images", s(&scene.join("mapping")), "--out", s(&out), "--features", "classic",
            "--intrinsics", s(&scene.join("intrinsics.txt")), "--poses", s(&scene.join("mapping_poses.txt")), "--quiet",
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    (scene, out)
}

/// The survey's frame: the scene in other units (feet-like scale), turned and far away.
fn survey() -> Similarity {
    Similarity { scale: 3.28, rotation: UnitQuaternion::from_euler_angles(0.05, -0.1, 2.4), translation: Vector3::new(4.5e5, 5.4e6, 120.0) }
}

/// Largest distance between a map's camera centres and the survey's, over every image.
fn largest_camera_error(bundle: &MapBundle, truth: &MapBundle, sim: &Similarity) -> f64 {
    bundle
        .images
        .iter()
        .zip(&truth.images)
        .map(|(a, t)| (a.pose.unwrap().center() - sim.apply(&t.pose.unwrap().center())).norm())
        .fold(0.0, f64::max)
}

#[test]
fn a_map_is_brought_into_a_surveyed_frame_by_cameras_or_control_points() {
    let dir = temp_dir("align");
    let (scene, map) = synthetic_map(dir.path());
    let original = std::fs::read(&map).unwrap();
    let truth = MapBundle::open(&map).unwrap();
    let sim = survey();
    let extent = {
        let centres: Vec<Vector3<f64>> = truth.images.iter().map(|im| sim.apply(&im.pose.unwrap().center())).collect();
        let lo = centres.iter().fold(centres[0], |a, b| a.inf(b));
        let hi = centres.iter().fold(centres[0], |a, b| a.sup(b));
        (hi - lo).norm()
    };

    // Five surveyed cameras, one of them mistyped by a few metres: RANSAC leaves it out.
    let picked = [0, 2, 5, 8, 11];
    let mut lines = String::new();
    for (k, &i) in picked.iter().enumerate() {
        let im = &truth.images[i];
        let mut pose = sim.transform_pose(&im.pose.unwrap());
        if k == 4 {
            pose.translation += Vector3::new(0.0, 0.0, 0.3 * extent);
        }
        lines += &format_pose_line(&im.name, &pose);
        lines.push('\n');
    }
    let surveyed = dir.path().join("surveyed.txt");
    std::fs::write(&surveyed, &lines).unwrap();
    let aligned = dir.path().join("aligned.db");
    let o = run("mapper", &["align", s(&map), "--poses", s(&surveyed), "--out", s(&aligned)]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = stdout(&o);
    println!("{text}");
    assert!(text.contains("4 inliers"), "{text}");
    let bundle = MapBundle::open(&aligned).unwrap();
    assert_eq!(std::fs::read(&map).unwrap(), original, "--out leaves the input bundle as it was");
    let error = largest_camera_error(&bundle, &truth, &sim);
    println!("cameras: largest error {error:.3e} over an extent of {extent:.1}");
    assert!(error < 1e-6 * extent, "{error} over {extent}");
    for (p, t) in bundle.points.iter().zip(&truth.points) {
        assert!((p.xyz - sim.apply(&t.xyz)).norm() < 1e-6 * extent);
    }
    let step = bundle.lineage.last().unwrap();
    assert_eq!(step.operation, LineageOperation::Align);
    assert_eq!(step.parent_sha256.as_deref(), Some(shared::files::sha256_of_file(&map).unwrap().as_str()));
    let record = step.alignment.as_ref().unwrap();
    assert_eq!(record.residuals.iter().filter(|r| !r.inlier).map(|r| r.name.as_str()).collect::<Vec<_>>(), [truth.images[11].name.as_str()]);
    assert!((record.scale - sim.scale).abs() < 1e-9 * sim.scale);
    assert_eq!(bundle.lineage[0].operation, LineageOperation::Build);
    let o = run("mapper", &["inspect", s(&aligned)]);
    assert!(stdout(&o).contains("align") && stdout(&o).contains("4 of 5 inliers"), "{}", stdout(&o));
    assert_eq!(bundle.geodetic_origin(), None, "no --geodetic-origin, no georeference");

    // Declared east-north-up at a WGS84 point: the map is georeferenced, until a later
    // alignment into a frame that is not.
    let origin: shared::georeference::GeodeticPoint = "-33.8568,151.2153,12".parse().unwrap();
    let (georeferenced, realigned) = (dir.path().join("georeferenced.db"), dir.path().join("realigned.db"));
    let o = run("mapper", &["align", s(&aligned), "--poses", s(&surveyed), "--geodetic-origin", "-33.8568,151.2153,12", "--out", s(&georeferenced)]);
    assert!(o.status.success() && stdout(&o).contains("it is georeferenced"), "{}", stderr(&o));
    assert_eq!(MapBundle::open(&georeferenced).unwrap().geodetic_origin(), Some(origin));
    let o = run("mapper", &["inspect", s(&georeferenced)]);
    assert!(stdout(&o).contains("into east-north-up metres at -33.8568000,151.2153000,12.00"), "{}", stdout(&o));
    let o = run("mapper", &["align", s(&georeferenced), "--poses", s(&surveyed), "--out", s(&realigned)]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(MapBundle::open(&realigned).unwrap().geodetic_origin(), None);
    let o = run("mapper", &["align", s(&aligned), "--poses", s(&surveyed), "--geodetic-origin", "95,2"]);
    assert!(!o.status.success() && stderr(&o).contains("latitude 95"), "{}", stderr(&o));

    // The photos' own GPS fixes (written by Pillow, scripts/geotag.py; no altitude, 2 m
    // accuracy): every camera's true centre turned and moved into east-north-up metres
    // at `origin`. The map lands on them, horizontally within the cameras' own height
    // spread, in a frame at the fixes' mean.
    let enu = Similarity { scale: 1.0, rotation: UnitQuaternion::from_euler_angles(0.0, 0.0, 0.7), translation: Vector3::new(250.0, -80.0, 0.0) };
    let fixes: Vec<(String, Vector3<f64>)> = truth.images.iter().map(|im| (im.name.clone(), enu.apply(&im.pose.unwrap().center()))).collect();
    let fixes_file = dir.path().join("fixes.txt");
    std::fs::write(&fixes_file, fixes.iter().map(|(n, p)| format!("{n} {} {} 2\n", p.x, p.y)).collect::<String>()).unwrap();
    let geotagged = dir.path().join("geotagged");
    geotag(&scene.join("mapping"), &geotagged, &fixes_file, Some("-33.8568,151.2153,12"));
    let by_gps = dir.path().join("by_gps.db");
    let o = run("mapper", &["align", s(&map), "--exif-gps", "--photos", s(&geotagged), "--out", s(&by_gps)]);
    assert!(o.status.success() && stdout(&o).contains("GPS fixes") && stdout(&o).contains("it is georeferenced"), "{}\n{}", stdout(&o), stderr(&o));
    let placed = MapBundle::open(&by_gps).unwrap();
    let at = placed.geodetic_origin().expect("georeferenced at the fixes' mean");
    for (im, (name, fix)) in placed.images.iter().zip(&fixes) {
        let centre = shared::georeference::GeodeticPoint::from_enu(im.pose.unwrap().center().into(), &at).enu_from(&origin);
        assert!((Vector3::new(centre[0], centre[1], 0.0) - Vector3::new(fix.x, fix.y, 0.0)).norm() < 0.1, "{name}: at {centre:?}, its fix at {fix:?}");
    }
    // Without a folder, the photos where the map was built from: they have no fix.
    let o = run("mapper", &["align", s(&map), "--exif-gps", "--out", s(&by_gps)]);
    assert!(!o.status.success() && stderr(&o).contains("no GPS fix in the EXIF of"), "{}", stderr(&o));

    // Control points: map points projected into every image that sees them, surveyed in
    // the moved frame. Pixel observations are exact, so the fit is too.
    let mut points = String::new();
    let mut observations = String::new();
    let step = truth.points.len() / 7;
    let mut used = 0;
    for (k, p) in truth.points.iter().enumerate().step_by(step).take(7) {
        let mut seen = 0;
        for im in &truth.images {
            let camera = &truth.cameras[&im.camera_id];
            let Some(px) = camera.project(&im.pose.unwrap().transform(&p.xyz)) else { continue };
            if px.x < 0.0 || px.y < 0.0 || px.x > camera.width as f64 - 1.0 || px.y > camera.height as f64 - 1.0 {
                continue;
            }
            observations += &format!("gcp{k} {} {} {}\n", im.name, px.x, px.y);
            seen += 1;
        }
        if seen >= 2 {
            let q = sim.apply(&p.xyz);
            points += &format!("gcp{k} {} {} {}\n", q.x, q.y, q.z);
            used += 1;
        }
    }
    assert!(used >= 5, "{used} control points seen twice");
    let (gcp, gcp_obs) = (dir.path().join("gcp.txt"), dir.path().join("gcp_obs.txt"));
    std::fs::write(&gcp, points).unwrap();
    std::fs::write(&gcp_obs, observations).unwrap();
    let o = run("mapper", &["align", s(&map), "--gcp", s(&gcp), "--gcp-observations", s(&gcp_obs), "--out", s(&aligned)]);
    assert!(o.status.success(), "{}", stderr(&o));
    let bundle = MapBundle::open(&aligned).unwrap();
    let error = largest_camera_error(&bundle, &truth, &sim);
    println!("control points: {used}, largest camera error {error:.3e}");
    assert!(error < 1e-6 * extent, "{error} over {extent}");
}

#[test]
fn an_alignment_with_too_few_references_is_refused_and_the_map_kept() {
    let dir = temp_dir("align-refused");
    let (_scene, map) = synthetic_map(dir.path());
    let original = std::fs::read(&map).unwrap();
    let truth = MapBundle::open(&map).unwrap();
    let file = dir.path().join("two.txt");
    let mut lines = String::new();
    for im in &truth.images[..2] {
        lines += &format_pose_line(&im.name, &im.pose.unwrap());
        lines.push('\n');
    }
    lines += &format_pose_line("not-in-the-map.jpg", &truth.images[2].pose.unwrap());
    std::fs::write(&file, lines).unwrap();
    let o = run("mapper", &["align", s(&map), "--poses", s(&file)]);
    let e = stderr(&o);
    assert!(!o.status.success());
    assert!(e.contains("at least 3") && e.contains("only 2") && e.contains("not-in-the-map.jpg: not an image of the map") && e.contains("not changed"), "{e}");
    assert_eq!(std::fs::read(&map).unwrap(), original);
    let o = run("mapper", &["align", s(&map), "--gcp", s(&file)]);
    assert!(!o.status.success() && stderr(&o).contains("--gcp-observations"), "{}", stderr(&o));
}

#[test]
fn a_map_built_from_an_exported_colmap_model_keeps_its_poses() {
    let dir = temp_dir("from-colmap");
    let (scene, map) = synthetic_map(dir.path());
    let model = dir.path().join("colmap");
    let o = run("mapper", &["export-colmap", s(&map), "--out", s(&model)]);
    assert!(o.status.success(), "{}", stderr(&o));
    // The folder has one image more than the model: it is left out and named.
    let images = dir.path().join("images");
    std::fs::create_dir(&images).unwrap();
    for e in std::fs::read_dir(scene.join("mapping")).unwrap() {
        let e = e.unwrap().path();
        std::fs::copy(&e, images.join(e.file_name().unwrap())).unwrap();
    }
    let query = std::fs::read_dir(scene.join("queries")).unwrap().next().unwrap().unwrap().path();
    std::fs::copy(&query, images.join("extra.png")).unwrap();
    let rebuilt = dir.path().join("rebuilt.db");
    let o = run("mapper", &["build", "--images", s(&images), "--from-colmap", s(&model), "--features", "classic", "--out", s(&rebuilt), "--quiet"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("1 images of") && stderr(&o).contains("extra.png"), "{}", stderr(&o));
    let (a, b) = (MapBundle::open(&map).unwrap(), MapBundle::open(&rebuilt).unwrap());
    let exported = read_poses(&scene.join("mapping_poses.txt")).unwrap();
    assert_eq!(b.images.len(), a.images.len());
    for (x, y) in a.images.iter().zip(&b.images) {
        let (p, q) = (x.pose.unwrap(), y.pose.unwrap());
        assert_eq!(x.name, y.name);
        assert!(p.position_error(&q) < 1e-9 && p.rotation_error_deg(&q) < 1e-9, "{}: {} m", x.name, p.position_error(&q));
        assert!(exported.contains_key(&y.name));
        assert_eq!(a.cameras[&x.camera_id], b.cameras[&y.camera_id], "the model's camera is used as given");
    }
    assert!(b.points.len() > 1000, "{} points triangulated", b.points.len());
    // --from-colmap with --poses is refused before any work.
    let o = run("mapper", &["build", "--images", s(&images), "--from-colmap", s(&model), "--poses", s(&scene.join("mapping_poses.txt")), "--out", s(&rebuilt)]);
    assert!(!o.status.success() && stderr(&o).contains("cannot be used with"), "{}", stderr(&o));
}
