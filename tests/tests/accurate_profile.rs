//! The `accurate` profile's own parts end to end, on one R2D2 + DISK map of the synthetic
//! scene of `localizer_synthetic`, rendered at 320x240 (R2D2's pyramid is the suite's
//! slowest network: 12 s per 640x480 query on the 2-core machine, 3 s at 320x240; the
//! test took 730 s at 640x480 and 207 s at this size):
//! - the featuremetric refinement on R2D2's and DISK's descriptor maps;
//! - INT8 variants: `scripts/quantize_models.py` writes r2d2's, chooses and checks the
//!   nodes it keeps in float and records the variant in its manifest; a map built with
//!   the float model localizes queries run with the variant (`--profile int8`) and the
//!   reverse, each saying which variant ran; a models directory whose r2d2 is another
//!   model altogether is refused.

mod common;
use common::*;
use std::path::Path;

fn quantize(out: &Path) {
    let o = std::process::Command::new(project_python())
        .arg(project_root().join("scripts/quantize_models.py"))
        .args(["--models", s(&models()), "--out", s(out), "--images", s(&sacre_coeur()), "--only", "r2d2"])
        .args(["--calibration-images", "3", "--calibration-size", "256", "--parity-images", "1", "--parity-size", "320"])
        // What this test checks is the parity search and the record; at 320 px the time
        // gate measures noise (r2d2 with its first convolution in float: 0.72x at the
        // profile's size, 0.82x here on an AVX2 machine), so it is opened.
        .args(["--max-time-ratio", "2.0"])
        .output()
        .expect("run the quantization tool");
    assert!(o.status.success(), "{}\n{}", stdout(&o), stderr(&o));
}

fn build(scene: &Path, models: &Path, map: &Path, profile: &str) {
    let o = run(
        "mapper",
        &[
            "build", "--images", s(&scene.join("mapping")), "--out", s(map), "--models", s(models), "--features", "r2d2,disk", "--max-image-size", "640",
            "--intrinsics", s(&scene.join("intrinsics.txt")), "--poses", s(&scene.join("mapping_poses.txt")), "--profile", profile, "--quiet",
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
}

/// Queries `map` with `profile`; the eval JSON and the per-query reports.
fn query(scene: &Path, models: &Path, map: &Path, profile: &str, dir: &Path) -> (serde_json::Value, serde_json::Value) {
    let (poses, report) = (dir.join(format!("poses_{profile}.txt")), dir.join(format!("report_{profile}.json")));
    let o = run(
        "localizer",
        &[
            "query", "--map", s(map), "--images", s(&scene.join("queries")), "--out", s(&poses), "--intrinsics", s(&scene.join("queries_intrinsics.txt")),
            "--models", s(models), "--report", s(&report), "--profile", profile, "--quiet",
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let ev = run("localizer", &["eval", "--poses", s(&poses), "--gt", s(&scene.join("queries_poses.txt")), "--json"]);
    assert!(ev.status.success(), "{}", stderr(&ev));
    (serde_json::from_slice(&ev.stdout).unwrap(), serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap())
}

fn network<'a>(report: &'a serde_json::Value, name: &str) -> &'a serde_json::Value {
    report[0]["networks"].as_array().unwrap().iter().find(|n| n["name"] == name).unwrap_or_else(|| panic!("no {name} in {report}"))
}

/// The featuremetric refinement: the networks run once more to keep descriptor patches
/// (and cache them), it moves the inliers' keypoints, and the queries stay localized; a
/// second run finds everything in the cache. Two of the queries, so that the suite's time
/// stays within its budget. The first run's report.
fn featuremetric_refinement(scene: &Path, models: &Path, map: &Path, dir: &Path) -> serde_json::Value {
    let fm_queries = dir.join("featuremetric_queries");
    std::fs::create_dir_all(&fm_queries).unwrap();
    let fm_names = ["query_000.png", "query_001.png"];
    for name in fm_names {
        std::fs::copy(scene.join("queries").join(name), fm_queries.join(name)).unwrap();
    }
    let fm_gt = dir.join("featuremetric_queries_poses.txt");
    let gt_lines: Vec<String> = std::fs::read_to_string(scene.join("queries_poses.txt")).unwrap().lines().filter(|l| fm_names.iter().any(|n| l.starts_with(n))).map(String::from).collect();
    assert_eq!(gt_lines.len(), fm_names.len());
    std::fs::write(&fm_gt, gt_lines.join("\n") + "\n").unwrap();
    let featuremetric = |out: &str| {
        let (poses, report) = (dir.join(format!("{out}.txt")), dir.join(format!("{out}.json")));
        let o = run(
            "localizer",
            &[
                "query", "--map", s(map), "--images", s(&fm_queries), "--out", s(&poses), "--intrinsics", s(&scene.join("queries_intrinsics.txt")), "--models",
                s(models), "--report", s(&report), "--cache", s(&dir.join("query_cache.sqlite")), "--profile", "accurate", "--quiet", "--set", "featuremetric_refinement=true",
            ],
        );
        assert!(o.status.success(), "{}", stderr(&o));
        let r: serde_json::Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
        (std::fs::read_to_string(&poses).unwrap(), r.as_array().unwrap().clone())
    };
    let (fm_poses, fm) = featuremetric("poses_featuremetric");
    assert_eq!(fm.len(), fm_names.len(), "{fm:?}");
    assert!(fm.iter().all(|q| q["localized"] == true && q["networks_cached"] == false), "{fm:?}");
    for q in &fm {
        let c = &q["counts"];
        let (moved, inliers) = (c["featuremetric_moved"].as_u64().unwrap(), c["final_inliers"].as_u64().unwrap());
        assert!(moved > inliers / 2 && moved <= inliers, "{q}");
        let shift = c["featuremetric_median_shift_px"].as_f64().unwrap();
        assert!(shift > 0.0 && shift < 1.5, "within the patch (one network pixel, 1 px at 320 px): {q}");
        assert!(q["timings_ms"]["featuremetric"].is_number(), "{q}");
        assert_eq!(c["keypoint_ray_moved"].as_u64().unwrap(), 0, "the featuremetric moves include the rays': {q}");
    }
    let fm_eval = dir.join("poses_featuremetric.txt");
    let ev = run("localizer", &["eval", "--poses", s(&fm_eval), "--gt", s(&fm_gt), "--json"]);
    let v: serde_json::Value = serde_json::from_slice(&ev.stdout).unwrap();
    assert_eq!(v["recall"][0]["fraction"].as_f64().unwrap(), 1.0, "{v}");
    let (again, fm_cached) = featuremetric("poses_featuremetric_cached");
    assert!(fm_cached.iter().all(|q| q["networks_cached"] == true), "{fm_cached:?}");
    assert_eq!(again, fm_poses, "the patches come back from the cache as they were computed");

    serde_json::Value::Array(fm)
}

#[test]
fn accurate_maps_refine_queries_featuremetrically_and_take_int8_variants_of_their_models() {
    let dir = temp_dir("int8");
    let int8 = dir.path().join("models");
    quantize(&int8);

    // The manifest: the float models, referenced where they are, and the variant.
    let manifest: toml::Table = toml::from_str(&std::fs::read_to_string(int8.join("models.toml")).unwrap()).unwrap();
    let entries = manifest["model"].as_array().unwrap();
    let float = entries.iter().find(|m| m["name"].as_str() == Some("r2d2")).expect("the float r2d2 is listed");
    let variant = entries.iter().find(|m| m["name"].as_str() == Some("r2d2-int8")).expect("r2d2-int8 is written");
    assert_eq!(variant["precision"].as_str(), Some("int8"));
    assert_eq!(variant["derived_from"]["sha256"].as_str(), float["sha256"].as_str());
    let kept: Vec<&str> = variant["quantization"]["float_nodes"].as_array().unwrap().iter().filter_map(|n| n.as_str()).collect();
    // Quantized, r2d2's two one-channel heads lose their parity (repeatability goes NaN
    // or uncorrelated): the tool must find that and keep them in float.
    assert!(kept.contains(&"/clf/Conv") && kept.contains(&"/sal/Conv"), "{kept:?}");
    let parity = &variant["quantization"]["parity"];
    assert!(parity["descriptors_cosine_median"].as_float().unwrap() >= 0.98, "{parity}");
    assert!(parity["repeatability_pearson"].as_float().unwrap() >= 0.95, "{parity}");
    assert!(!entries.iter().any(|m| m["name"].as_str() == Some("espnet-int8")), "--only r2d2 quantizes r2d2 alone");

    let scene = dir.path().join("scene");
    synthetic_scene(&scene, &["--seed", "11", "--mapping", "10", "--queries", "4", "--no-depth-preview", "--width", "320", "--height", "240"]);

    // A float map: the accurate profile's queries with the featuremetric refinement
    // (in float), and the queries of its INT8 variant.
    let float_map = dir.path().join("float.db");
    build(&scene, &int8, &float_map, "accurate");
    let accurate_report = featuremetric_refinement(&scene, &int8, &float_map, dir.path());
    assert_eq!(network(&accurate_report, "r2d2")["precision"], "float32");
    assert!(network(&accurate_report, "r2d2").get("variant").is_none(), "{accurate_report}");
    let (fast, fast_report) = query(&scene, &int8, &float_map, "int8", dir.path());
    assert_eq!(network(&fast_report, "r2d2")["precision"], "int8");
    assert_eq!(network(&fast_report, "r2d2")["variant"]["name"], "r2d2-int8");
    assert_eq!(network(&fast_report, "espnet")["precision"], "float32", "espnet has no variant here");
    assert_eq!(fast["recall"][0]["fraction"].as_f64().unwrap(), 1.0, "int8 queries of the float map: {fast}");

    // A map built with the variant records it, and takes float queries.
    let int8_map = dir.path().join("int8.db");
    build(&scene, &int8, &int8_map, "int8");
    let models = inspect(&int8_map)["models"].clone();
    let r2d2 = models.as_array().unwrap().iter().find(|m| m["name"] == "r2d2").unwrap_or_else(|| panic!("{models}"));
    assert_eq!((r2d2["precision"].as_str(), r2d2["variant"]["name"].as_str()), (Some("int8"), Some("r2d2-int8")), "{models}");
    assert_eq!(r2d2["sha256"].as_str(), float["sha256"].as_str(), "a map names the float model its descriptors belong to");
    let (reverse, _) = query(&scene, &int8, &int8_map, "accurate", dir.path());
    assert_eq!(reverse["recall"][0]["fraction"].as_f64().unwrap(), 1.0, "accurate queries of the INT8 map: {reverse}");

    // A models directory whose `r2d2` is another network (disk's file) is refused.
    let other = dir.path().join("other_models");
    std::fs::create_dir_all(&other).unwrap();
    let mut text = String::new();
    for m in entries.iter().filter(|m| m.get("derived_from").is_none()) {
        let mut m = m.as_table().unwrap().clone();
        let file = int8.join(m["file"].as_str().unwrap());
        m.insert("file".into(), s(&file.canonicalize().unwrap()).into());
        if m["name"].as_str() == Some("r2d2") {
            let disk = entries.iter().find(|d| d["name"].as_str() == Some("disk")).unwrap();
            m.insert("file".into(), s(&int8.join(disk["file"].as_str().unwrap()).canonicalize().unwrap()).into());
            m.insert("sha256".into(), disk["sha256"].clone());
        }
        text += &format!("[[model]]\n{}\n", toml::to_string(&m).unwrap());
    }
    std::fs::write(other.join("models.toml"), text).unwrap();
    let o = run(
        "localizer",
        &["query", "--map", s(&float_map), "--images", s(&scene.join("queries")), "--out", s(&dir.path().join("p.txt")), "--models", s(&other), "--quiet"],
    );
    assert!(!o.status.success());
    assert!(stderr(&o).contains("describes images differently"), "{}", stderr(&o));
}
