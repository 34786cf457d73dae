//! `localizer query` end to end on the synthetic scene (cars moved, lighting changed),
//! with the real models, and on bad input.

mod common;
use common::*;
use std::path::Path;

fn build_map(scene: &Path, out: &Path) {
    let o = run(
        "mapper",
        &[
            "build", "--images", s(&scene.join("mapping")), "--out", s(out), "--models", s(&models()), "--features", "r2d2,disk",
            "--max-image-size", "640", "--intrinsics", s(&scene.join("intrinsics.txt")), "--poses", s(&scene.join("mapping_poses.txt")), "--quiet",
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
}

#[test]
fn synthetic_queries_are_localized_within_a_quarter_metre_and_two_degrees() {
    let dir = temp_dir("loc");
    let scene = dir.path().join("scene");
    synthetic_scene(&scene, &["--seed", "11", "--mapping", "10", "--queries", "4", "--no-depth-preview"]);
    let map = dir.path().join("map.db");
    build_map(&scene, &map);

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
            "query", "--map", s(&map), "--images", s(&queries), "--out", s(&poses), "--intrinsics", s(&intr_path), "--models", s(&models()),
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
    for key in ["total", "decode", "net_r2d2", "net_disk", "net_espnet", "net_pydnet", "retrieval", "matching_scw", "ransac", "dcv"] {
        assert!(first["timings_ms"][key].is_number(), "timing {key} missing: {first}");
    }
    // The focal from the file, refined within focal_tolerance when that fits better.
    assert!(first["focal_source"] == "file" || first["focal_source"] == "refined", "{first}");
    assert!(entries.iter().any(|q| q["name"] == "zz_broken.png" && q["localized"] == false && q["failure"].as_str().unwrap().contains("zz_broken.png")));

    assert!(entries.iter().all(|q| q["networks_cached"] == false), "the first run computes every output");

    // The same queries again through the cache: no network runs, and the same poses.
    let cached_report = dir.path().join("report_cached.json");
    let poses_cached = dir.path().join("poses_cached.txt");
    let o = run(
        "localizer",
        &[
            "query", "--map", s(&map), "--images", s(&queries), "--out", s(&poses_cached), "--intrinsics", s(&intr_path), "--models",
            s(&models()), "--report", s(&cached_report), "--cache", s(&dir.path().join("query_cache.sqlite")), "--quiet",
        ],
    );
    // --quiet silences progress, not lost input.
    assert!(!o.status.success() && stderr(&o).contains("zz_broken.png"), "{}", stderr(&o));
    assert_eq!(std::fs::read_to_string(&poses_cached).unwrap(), std::fs::read_to_string(&poses).unwrap());
    let rc: serde_json::Value = serde_json::from_slice(&std::fs::read(&cached_report).unwrap()).unwrap();
    let localized: Vec<_> = rc.as_array().unwrap().iter().filter(|q| q["localized"] == true).collect();
    assert_eq!(localized.len(), entries.iter().filter(|q| q["localized"] == true).count(), "{rc}");
    assert!(localized.iter().all(|q| q["networks_cached"] == true), "{rc}");

    // A bundle of another schema version, and a truncated bundle, are refused by name.
    let other = dir.path().join("other.db");
    std::fs::copy(&map, &other).unwrap();
    let db = rusqlite::Connection::open(&other).unwrap();
    db.execute("UPDATE metadata SET value = '99' WHERE key = 'schema_version'", []).unwrap();
    drop(db);
    let o = run("localizer", &["query", "--map", s(&other), "--images", s(&queries), "--out", s(&dir.path().join("p2.txt")), "--models", s(&models())]);
    assert!(!o.status.success() && stderr(&o).contains("schema version 99") && stderr(&o).contains("other.db"), "{}", stderr(&o));
    let truncated = dir.path().join("truncated.db");
    let bytes = std::fs::read(&map).unwrap();
    std::fs::write(&truncated, &bytes[..bytes.len() / 3]).unwrap();
    let o = run("localizer", &["query", "--map", s(&truncated), "--images", s(&queries), "--out", s(&dir.path().join("p3.txt")), "--models", s(&models())]);
    assert!(!o.status.success() && stderr(&o).contains("truncated.db"), "{}", stderr(&o));
}
