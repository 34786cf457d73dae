//! `localizer query` end to end on the synthetic scene (cars moved, lighting changed),
//! with the real models of the default (`standard`) profile, and on bad input. The
//! `accurate` profile's own parts (featuremetric refinement, INT8 variants) are tested in
//! `accurate_profile.rs`.

mod common;
use common::*;
use std::path::Path;

fn build_map(scene: &Path, out: &Path) {
    let o = run(
        "mapper",
        &[
            "build", "--images", s(&scene.join("mapping")), "--out", s(out), "--models", s(&project_models()), "--intrinsics", s(&scene.join("intrinsics.txt")), "--poses", s(&scene.join("mapping_poses.txt")), "--quiet",
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
}

/// The map's tracks, their views labelled with the scene's true labels corrupted by a
/// known confusion: the mapper's measurement of the segmentation model
/// (`calibrate_networks`) matches the truth to within 2 percentage points per entry, and
/// the calibrated SCC decides by it.
fn measured_confusion_matches_a_known_one(scene: &Path, map: &Path) {
    use shared::localization::rules::{RuleSource, SccVerdict, SemanticRules};
    let mut bundle = shared::bundle::MapBundle::open(map).unwrap();
    let id = |name: &str| bundle.labels.index_of(name).unwrap_or_else(|| panic!("no label {name}"));
    let (road, sidewalk, building, vegetation, sky, car) = (id("road"), id("sidewalk"), id("building"), id("vegetation"), id("sky"), id("car"));
    // The scene's labels are Cityscapes train ids (data_samples README).
    let from_scene = |v: u8| match v {
        0 => road,
        1 => sidewalk,
        2 => building,
        8 => vegetation,
        10 => sky,
        13 => car,
        _ => shared::semantics::UNLABELED,
    };
    let confusion = data_samples::LabelConfusion {
        rows: [(building, vec![(building, 0.7), (car, 0.2), (vegetation, 0.1)]), (sidewalk, vec![(sidewalk, 0.85), (road, 0.15)]), (car, vec![(car, 0.6), (building, 0.4)])].into(),
    };
    let mut truth: Vec<Vec<Vec<u8>>> = Vec::new();
    for (i, (im, features)) in bundle.catalog.images.iter().zip(bundle.features.iter_mut()).enumerate() {
        let stem = Path::new(&im.name).file_stem().unwrap().to_string_lossy().to_string();
        let gt = image::open(scene.join("labels").join(format!("{stem}.png"))).unwrap().to_luma8();
        let mut per_extractor = Vec::new();
        for (x, f) in features.iter_mut().enumerate() {
            let t: Vec<u8> = f
                .features
                .keypoints
                .iter()
                .map(|k| from_scene(gt.get_pixel((k.x.round().max(0.0) as u32).min(gt.width() - 1), (k.y.round().max(0.0) as u32).min(gt.height() - 1))[0]))
                .collect();
            f.labels = confusion.corrupt(&t, (i * 8 + x) as u64);
            per_extractor.push(t);
        }
        truth.push(per_extractor);
    }
    let calibration = shared::mapping::calibrate_networks(&bundle, &[]);
    let measured = calibration.segmentation.as_ref().expect("the map has labels").confusion();
    // The truth: over ordered pairs of two views of one track, with true labels t_i and
    // t_j, the expected pairs (a, b) are sum K[t_i][a] K[t_j][b].
    let n = bundle.labels.names.len();
    let mut tracks: Vec<Vec<u8>> = vec![Vec::new(); bundle.points.len()];
    for o in &bundle.observations {
        let t = truth[o.image as usize][o.extractor as usize][o.keypoint as usize];
        if t != shared::semantics::UNLABELED {
            tracks[o.point_id as usize].push(t);
        }
    }
    let mut expected = vec![vec![0.0f64; n]; n];
    for track in &tracks {
        for (i, &ti) in track.iter().enumerate() {
            for (j, &tj) in track.iter().enumerate() {
                if i != j {
                    for (a, row) in expected.iter_mut().enumerate() {
                        for (b, cell) in row.iter_mut().enumerate() {
                            *cell += confusion.probability(ti, a as u8) * confusion.probability(tj, b as u8);
                        }
                    }
                }
            }
        }
    }
    // Rows with at least 2,000 view pairs: there sampling alone moves an entry by about
    // 1 point, so 2 points tell a right estimate from a wrong one.
    let mut checked = Vec::new();
    for a in 0..n {
        let row: f64 = expected[a].iter().sum();
        if row < 2000.0 {
            continue;
        }
        for b in 0..n {
            let want = expected[a][b] / row;
            assert!((measured[a][b] - want).abs() < 0.02, "confusion {} as {}: measured {:.4}, truth {want:.4}", bundle.labels.names[a], bundle.labels.names[b], measured[a][b]);
        }
        checked.push(bundle.labels.names[a].clone());
    }
    println!("confusion checked against the truth on {checked:?}");
    assert!(checked.len() >= 3 && checked.contains(&"building".to_string()) && checked.contains(&"car".to_string()), "labels with enough view pairs: {checked:?}");
    // SCC with this map: the confused pairs go together, the others do not; parked cars
    // make 3D points, so "car" is not removed as dynamic (the plain rules remove it).
    let config = shared::localization::LocalizerConfig::default();
    let rules = SemanticRules::for_map(&bundle.labels, &calibration, RuleSource::Calibrated, &config);
    // Kept where the plain rules would remove: KeptByMap.
    assert_eq!(rules.check(car, building), SccVerdict::KeptByMap, "{:?}", rules.report);
    assert_eq!(rules.check(vegetation, building), SccVerdict::KeptByMap, "{:?}", rules.report);
    assert_eq!(rules.check(building, building), SccVerdict::Keep, "{:?}", rules.report);
    assert_eq!(rules.check(road, building), SccVerdict::LabelMismatch, "{:?}", rules.report);
    // Every pair of a checked label and a scene label that no track's true labels bring
    // together is a mismatch (which pairs the truth has depends on where the extractor puts
    // its keypoints: ALIKED's on rooflines have sky and building in one track).
    let mut never_together = 0;
    let checked_ids: Vec<u8> = checked.iter().map(|name| bundle.labels.index_of(name).unwrap()).collect();
    for &a in &checked_ids {
        for b in [road, sidewalk, building, vegetation, sky] {
            if a != b && a != car && expected[a as usize][b as usize] == 0.0 {
                assert_eq!(rules.check(a, b), SccVerdict::LabelMismatch, "{} and {}: {:?}", bundle.labels.names[a as usize], bundle.labels.names[b as usize], rules.report);
                never_together += 1;
            }
        }
    }
    assert!(never_together >= 1, "pairs the truth never has in one track: {never_together}");
    let plain = SemanticRules::for_map(&bundle.labels, &calibration, RuleSource::Plain, &config);
    assert_eq!((plain.check(car, building), plain.check(vegetation, building)), (SccVerdict::Dynamic, SccVerdict::LabelMismatch));
}

#[test]
fn synthetic_queries_are_localized_within_a_quarter_metre_and_two_degrees() {
    let dir = temp_dir("loc");
    let scene = dir.path().join("scene");
    synthetic_scene(&scene, &["--seed", "11", "--mapping", "10", "--queries", "4", "--no-depth-preview"]);
    let map = dir.path().join("map.db");
    build_map(&scene, &map);
    measured_confusion_matches_a_known_one(&scene, &map);

    // Queries: the four renders, a corrupt file, and one with intrinsics of another size.
    let queries = dir.path().join("queries");
    std::fs::create_dir_all(&queries).unwrap();
    for e in std::fs::read_dir(scene.join("queries")).unwrap() {
        let p = e.unwrap().path();
        std::fs::copy(&p, queries.join(p.file_name().unwrap())).unwrap();
    }
    std::fs::write(queries.join("zz_broken.png"), b"not a png").unwrap();
    let mut intr = std::fs::read_to_string(scene.join("queries_intrinsics.txt")).unwrap();
    std::fs::copy(scene.join("queries/query_000.png"), queries.join("zz_resized.png")).unwrap();
    intr += "zz_resized.png PINHOLE 1280 960 1152 1152 640 480\n";
    let intr_path = dir.path().join("intrinsics.txt");
    std::fs::write(&intr_path, intr).unwrap();

    let poses = dir.path().join("poses.txt");
    let report = dir.path().join("report.json");
    let o = run(
        "localizer",
        &[
            "query", "--map", s(&map), "--images", s(&queries), "--out", s(&poses), "--intrinsics", s(&intr_path), "--models", s(&project_models()),
            "--report", s(&report), "--viz", s(&dir.path().join("viz")), "--cache", s(&dir.path().join("query_cache.sqlite")),
        ],
    );
    // The two queries that could not be tried fail the command, after the others are done.
    assert!(!o.status.success(), "{}", stderr(&o));
    let e = stderr(&o);
    assert!(e.contains("zz_broken.png") && e.contains("zz_resized.png") && e.contains("1280x960"), "{e}");
    assert!(e.contains("2 of 6 queries could not be tried") && !e.contains("panicked"), "{e}");

    for picture in ["query_000_scc.png", "query_000_dcv.png"] {
        let img = image::open(dir.path().join("viz").join(picture)).unwrap_or_else(|e| panic!("{picture}: {e}")).to_rgb8();
        assert_eq!(img.height(), 480);
        assert!(img.pixels().any(|p| p.0 == [0, 255, 255]), "{picture} shows no cyan match");
    }
    let ev = run("localizer", &["eval", "--poses", s(&poses), "--gt", s(&scene.join("queries_poses.txt")), "--json"]);
    let v: serde_json::Value = serde_json::from_slice(&ev.stdout).unwrap();
    println!("{v}");
    assert_eq!(v["total"], 4);
    assert_eq!(v["recall"][0]["fraction"].as_f64().unwrap(), 1.0, "{v}");

    // Ground truth in another frame (a known similarity away): --align-to-map fits it back
    // on the shared mapping cameras, and --relative divides by the map's scene scale.
    let moved = shared::geometry::Similarity {
        scale: 2.5,
        rotation: nalgebra::UnitQuaternion::from_euler_angles(0.3, -0.2, 1.1),
        translation: nalgebra::Vector3::new(4.0, -7.0, 2.0),
    };
    let mut all = shared::geometry::read_poses(&scene.join("mapping_poses.txt")).unwrap();
    all.extend(shared::geometry::read_poses(&scene.join("queries_poses.txt")).unwrap());
    let text: String = all.iter().map(|(n, p)| shared::geometry::format_pose_line(n, &moved.transform_pose(p)) + "\n").collect();
    let moved_gt = dir.path().join("moved_gt.txt");
    std::fs::write(&moved_gt, text).unwrap();
    let ev = run("localizer", &["eval", "--poses", s(&poses), "--gt", s(&moved_gt), "--align-to-map", s(&map), "--json"]);
    assert!(ev.status.success(), "{}", stderr(&ev));
    let aligned: serde_json::Value = serde_json::from_slice(&ev.stdout).unwrap();
    assert_eq!(aligned["total"], 4, "only the queries are evaluated: {aligned}");
    assert!((aligned["median_position_error_m"].as_f64().unwrap() - v["median_position_error_m"].as_f64().unwrap()).abs() < 1e-6, "{aligned} vs {v}");
    assert!(aligned["alignment"]["max_camera_residual_fraction"].as_f64().unwrap() < 1e-6, "{aligned}");
    let ev = run("localizer", &["eval", "--poses", s(&poses), "--gt", s(&moved_gt), "--align-to-map", s(&map), "--relative", "--json"]);
    let relative: serde_json::Value = serde_json::from_slice(&ev.stdout).unwrap();
    let scale = aligned["alignment"]["scene_scale"].as_f64().unwrap();
    assert!((relative["median_position_error_m"].as_f64().unwrap() * scale - v["median_position_error_m"].as_f64().unwrap()).abs() < 1e-6, "{relative}");

    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    let entries = r.as_array().unwrap();
    assert_eq!(entries.len(), 6);
    let first = &entries[0];
    assert_eq!(first["localized"], true);
    assert!(first["counts"]["scc_dynamic"].as_u64().unwrap() > 0 || first["counts"]["scc_label_mismatch"].as_u64().unwrap() > 0, "{first}");
    // The map's keypoints are sub-pixel and its extractor ALIKED: by default the
    // final pose is refined against the map keypoints' rays, every inlier's query
    // keypoint moved by its map keypoint's residual (well under a pixel).
    for q in entries.iter().filter(|q| q["localized"] == true) {
        let c = &q["counts"];
        assert_eq!(c["keypoint_ray_moved"], c["final_inliers"], "{q}");
        let shift = c["keypoint_ray_median_shift_px"].as_f64().unwrap();
        assert!(shift > 0.0 && shift < 1.0, "{q}");
    }
    // The rules SCC and DCV decided with, and the map's statistics behind them.
    assert_eq!(first["rules"]["scc"]["rules"], "calibrated", "{first}");
    assert!(first["rules"]["scc"]["min_likelihood_ratio"].is_number(), "{first}");
    assert_eq!(first["rules"]["dcv"]["rules"], "calibrated", "{first}");
    assert!(first["rules"]["dcv"]["median_rank_correlation"].is_number() && first["rules"]["dcv"]["threshold"].is_number(), "{first}");
    for key in ["total", "decode", "net_aliked-n16", "net_espnet", "net_pydnet", "retrieval", "matching_scw", "ransac", "dcv"] {
        assert!(first["timings_ms"][key].is_number(), "timing {key} missing: {first}");
    }
    // The focal from the file, used as given.
    assert_eq!(first["focal_source"], "file", "{first}");
    assert!(entries.iter().any(|q| q["name"] == "zz_broken.png" && q["localized"] == false && q["failure"].as_str().unwrap().contains("zz_broken.png")));

    assert!(entries.iter().all(|q| q["networks_cached"] == false), "the first run computes every output");

    // The same queries again through the cache: no network runs, and the same poses.
    let cached_report = dir.path().join("report_cached.json");
    let poses_cached = dir.path().join("poses_cached.txt");
    let o = run(
        "localizer",
        &[
            "query", "--map", s(&map), "--images", s(&queries), "--out", s(&poses_cached), "--intrinsics", s(&intr_path), "--models",
            s(&project_models()), "--report", s(&cached_report), "--cache", s(&dir.path().join("query_cache.sqlite")), "--quiet",
        ],
    );
    // --quiet silences progress, not lost input.
    assert!(!o.status.success() && stderr(&o).contains("zz_broken.png"), "{}", stderr(&o));
    assert_eq!(std::fs::read_to_string(&poses_cached).unwrap(), std::fs::read_to_string(&poses).unwrap());
    let rc: serde_json::Value = serde_json::from_slice(&std::fs::read(&cached_report).unwrap()).unwrap();
    let localized: Vec<_> = rc.as_array().unwrap().iter().filter(|q| q["localized"] == true).collect();
    assert_eq!(localized.len(), entries.iter().filter(|q| q["localized"] == true).count(), "{rc}");
    assert!(localized.iter().all(|q| q["networks_cached"] == true), "{rc}");

    position_prior_keeps_retrieval_to_the_images_within_it(&scene, &map, &dir.path().join("query_cache.sqlite"));
    a_geotagged_query_keeps_retrieval_near_its_fix_on_a_georeferenced_map(&scene, &map, &dir.path().join("query_cache.sqlite"));
    retrieval_by_codes_finds_what_brute_force_finds(&scene, &map, &dir.path().join("query_cache.sqlite"));

    // The featuremetric refinement reads descriptor maps, which ALIKED does not give:
    // asked for, it is refused by name instead of doing nothing.
    let o = run(
        "localizer",
        &["query", "--map", s(&map), "--images", s(&scene.join("queries")), "--out", s(&dir.path().join("fm.txt")), "--models", s(&project_models()), "--set", "featuremetric_refinement=true", "--quiet"],
    );
    assert!(!o.status.success() && stderr(&o).contains("featuremetric") && stderr(&o).contains("aliked-n16"), "{}", stderr(&o));

    // A bundle of another schema version, and a truncated bundle, are refused by name.
    let other = dir.path().join("other.db");
    std::fs::copy(&map, &other).unwrap();
    let db = rusqlite::Connection::open(&other).unwrap();
    db.execute("UPDATE metadata SET value = '99' WHERE key = 'schema_version'", []).unwrap();
    drop(db);
    let o = run("localizer", &["query", "--map", s(&other), "--images", s(&queries), "--out", s(&dir.path().join("p2.txt")), "--models", s(&project_models())]);
    assert!(!o.status.success() && stderr(&o).contains("schema version 99") && stderr(&o).contains("other.db"), "{}", stderr(&o));
    let truncated = dir.path().join("truncated.db");
    let bytes = std::fs::read(&map).unwrap();
    std::fs::write(&truncated, &bytes[..bytes.len() / 3]).unwrap();
    let o = run("localizer", &["query", "--map", s(&truncated), "--images", s(&queries), "--out", s(&dir.path().join("p3.txt")), "--models", s(&project_models())]);
    assert!(!o.status.success() && stderr(&o).contains("truncated.db"), "{}", stderr(&o));
}

/// `--near`: retrieval chooses among the map images whose camera lies within the prior,
/// a prior with none in it fails the query with the reason, and a malformed one is refused.
fn position_prior_keeps_retrieval_to_the_images_within_it(scene: &Path, map: &Path, cache: &Path) {
    let truth = shared::geometry::read_poses(&scene.join("queries_poses.txt")).unwrap()["query_000.png"].center();
    let mapping = shared::geometry::read_poses(&scene.join("mapping_poses.txt")).unwrap();
    let mut distances: Vec<(f64, String)> = mapping.iter().map(|(n, p)| ((p.center() - truth).norm(), n.clone())).collect();
    distances.sort_by(|a, b| a.0.total_cmp(&b.0));
    // A radius that takes the nearest half of the map's cameras.
    let radius = (distances[distances.len() / 2 - 1].0 + distances[distances.len() / 2].0) / 2.0;
    let within: Vec<&String> = distances.iter().filter(|(d, _)| *d <= radius).map(|(_, n)| n).collect();
    let near = format!("{},{},{},{radius}", truth.x, truth.y, truth.z);
    let query = scene.join("queries/query_000.png");
    let (poses, report) = (scene.join("prior_poses.txt"), scene.join("prior_report.json"));
    let intrinsics = scene.join("queries_intrinsics.txt");
    let args = |near: &str| -> Vec<String> {
        ["query", "--map", s(map), "--images", s(&query), "--out", s(&poses), "--report", s(&report), "--intrinsics", s(&intrinsics), "--models", s(&project_models()), "--cache", s(cache), "--quiet", "--near", near]
            .iter()
            .map(|a| a.to_string())
            .collect()
    };
    let o = run("localizer", &args(&near).iter().map(String::as_str).collect::<Vec<_>>());
    assert!(o.status.success(), "{}", stderr(&o));
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    let q = &r[0];
    assert_eq!(q["localized"], true, "{q}");
    assert_eq!(q["prior"]["images_within"].as_u64().unwrap() as usize, within.len(), "{q}");
    assert_eq!(q["prior"]["horizontal"], false, "{q}");
    let candidates = q["candidates"].as_array().unwrap();
    assert!(!candidates.is_empty() && candidates.iter().all(|c| within.iter().any(|n| **n == c["image"].as_str().unwrap())), "a candidate outside the prior: {q}");

    // A prior a kilometre away holds no map camera: not localized, and why.
    let o = run("localizer", &args(&format!("{},{},{radius}", truth.x + 1000.0, truth.y)).iter().map(String::as_str).collect::<Vec<_>>());
    assert!(o.status.success(), "{}", stderr(&o));
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    assert_eq!(r[0]["localized"], false);
    assert!(r[0]["failure"].as_str().unwrap().contains("position prior") && r[0]["prior"]["images_within"] == 0, "{}", r[0]);
    assert!(std::fs::read_to_string(&poses).unwrap().is_empty());

    let o = run("localizer", &args("1,2").iter().map(String::as_str).collect::<Vec<_>>());
    assert!(!o.status.success() && stderr(&o).contains("X,Y,R or X,Y,Z,R"), "{}", stderr(&o));
}

/// A query photo with a GPS fix in its EXIF (written by Pillow, `scripts/geotag.py`, as
/// a phone would): on a map that is not georeferenced the fix is not used and the report
/// says why; once `mapper align --geodetic-origin` places the map on the Earth, the fix
/// becomes a horizontal prior at the true camera (to a millimetre: the script's WGS84
/// conversion and the toolkit's agree) and retrieval keeps to the map cameras within
/// `gps_prior_radius` of it; `use_exif_gps=false` ignores it.
fn a_geotagged_query_keeps_retrieval_near_its_fix_on_a_georeferenced_map(scene: &Path, map: &Path, cache: &Path) {
    let origin: shared::georeference::GeodeticPoint = "48.8867,2.3431,130".parse().unwrap();
    let truth = shared::geometry::read_poses(&scene.join("queries_poses.txt")).unwrap()["query_000.png"].center();
    let mapping = shared::geometry::read_poses(&scene.join("mapping_poses.txt")).unwrap();
    let mut distances: Vec<f64> = mapping.values().map(|p| (p.center() - truth).xy().norm()).collect();
    distances.sort_by(f64::total_cmp);
    let radius = (distances[distances.len() / 2 - 1] + distances[distances.len() / 2]) / 2.0;
    let at = shared::georeference::GeodeticPoint::from_enu(truth.into(), &origin);
    let geotagged = scene.join("geotagged");
    let fixes = scene.join("fixes.txt");
    std::fs::write(&fixes, format!("query_000.png {} {}\n", at.latitude_deg, at.longitude_deg)).unwrap();
    geotag(&scene.join("queries"), &geotagged, &fixes, None);
    let query = geotagged.join("query_000.png");
    let (poses, report) = (scene.join("gps_poses.txt"), scene.join("gps_report.json"));
    let (intrinsics, models) = (scene.join("queries_intrinsics.txt"), project_models());
    let localize = |map: &Path, extra: &[&str]| -> serde_json::Value {
        let mut args = vec!["query", "--map", s(map), "--images", s(&query), "--out", s(&poses), "--report", s(&report), "--intrinsics", s(&intrinsics), "--models", s(&models), "--cache", s(cache), "--quiet"];
        args.extend_from_slice(extra);
        let o = run("localizer", &args);
        assert!(o.status.success(), "{}", stderr(&o));
        serde_json::from_slice::<serde_json::Value>(&std::fs::read(&report).unwrap()).unwrap()[0].clone()
    };
    let plain = localize(map, &[]);
    assert!(plain["prior"].is_null() && plain["prior_note"].as_str().unwrap().contains("not georeferenced"), "{plain}");

    let georeferenced = scene.join("map_georeferenced.db");
    let o = run("mapper", &["align", s(map), "--poses", s(&scene.join("mapping_poses.txt")), "--geodetic-origin", &origin.to_string(), "--out", s(&georeferenced)]);
    assert!(o.status.success(), "{}", stderr(&o));
    let radius_setting = format!("gps_prior_radius={radius}");
    let q = localize(&georeferenced, &["--set", &radius_setting]);
    assert_eq!(q["localized"], true, "{q}");
    let prior = &q["prior"];
    assert_eq!((prior["source"]["kind"].as_str(), prior["horizontal"].as_bool()), (Some("exif_gps"), Some(true)), "{q}");
    let near: Vec<f64> = prior["near"].as_str().unwrap().split(',').map(|v| v.parse().unwrap()).collect();
    assert!((near[0] - truth.x).abs() < 1e-3 && (near[1] - truth.y).abs() < 1e-3 && (near[2] - radius).abs() < 1e-9, "the fix lands at {near:?}, the camera is at {truth:?}");
    assert_eq!(prior["images_within"].as_u64().unwrap() as usize, distances.iter().filter(|d| **d <= radius).count(), "{q}");
    let within = |name: &str| (mapping[name].center() - truth).xy().norm() <= radius;
    assert!(q["candidates"].as_array().unwrap().iter().all(|c| within(c["image"].as_str().unwrap())), "a candidate outside the fix's region: {q}");
    let ignored = localize(&georeferenced, &["--set", &radius_setting, "--set", "use_exif_gps=false"]);
    assert!(ignored["prior"].is_null() && ignored["prior_note"].is_null(), "{ignored}");
}

/// `--retrieval codes`: the bundle stores each global descriptor's sign codes, and a
/// query retrieving by them (shortlist, then the shortlisted descriptors read and ranked)
/// gives the poses brute force gives; damaged codes are refused by table and row.
fn retrieval_by_codes_finds_what_brute_force_finds(scene: &Path, map: &Path, cache: &Path) {
    let db = rusqlite::Connection::open(map).unwrap();
    let count = |table: &str| db.query_row(&format!("SELECT COUNT(*) FROM {table}"), [], |r| r.get::<_, i64>(0)).unwrap();
    assert!(count("retrieval_codes") > 0 && count("retrieval_codes") == count("images"), "one code per image");
    drop(db);
    let query = |mode: &str, map: &Path, out: &Path| {
        let o = run(
            "localizer",
            &["query", "--map", s(map), "--images", s(&scene.join("queries")), "--out", s(out), "--intrinsics", s(&scene.join("queries_intrinsics.txt")), "--models", s(&project_models()), "--cache", s(cache), "--quiet", "--retrieval", mode],
        );
        (o.status.success(), stderr(&o))
    };
    let (exact, codes) = (scene.join("exact_poses.txt"), scene.join("codes_poses.txt"));
    assert!(query("exact", map, &exact).0 && query("codes", map, &codes).0);
    let exact = std::fs::read_to_string(&exact).unwrap();
    assert!(!exact.is_empty() && exact == std::fs::read_to_string(&codes).unwrap());

    let damaged = scene.join("damaged_codes.db");
    std::fs::copy(map, &damaged).unwrap();
    let db = rusqlite::Connection::open(&damaged).unwrap();
    db.execute("UPDATE retrieval_codes SET data = x'00' WHERE image_id = 1", []).unwrap();
    drop(db);
    let (ok, e) = query("codes", &damaged, &scene.join("damaged_poses.txt"));
    assert!(!ok && e.contains("retrieval_codes") && e.contains("image 1") && e.contains("damaged_codes.db"), "{e}");
}
