//! Which extractors a map holds is named, not implied: `mapper build` describes images
//! with its profile's extractors (or `--features`), whatever else the models directory
//! holds, and a map built with several profiles' extractors serves each profile's queries
//! with that profile's own (the synthetic street at its surveyed poses, with the real
//! models of `../shared/models` and `../shared/models-xfeat`).

mod common;
use common::*;
use std::path::Path;

fn build(scene: &Path, models: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    let (images, intrinsics, poses) = (scene.join("mapping"), scene.join("intrinsics.txt"), scene.join("mapping_poses.txt"));
    let mut args = vec!["build", "--images", s(&images), "--out", s(out), "--models", s(models), "--intrinsics", s(&intrinsics), "--poses", s(&poses), "--quiet"];
    args.extend_from_slice(extra);
    run("mapper", &args)
}

/// `localizer query` of the scene's queries; the poses file's text and the reports.
fn query(scene: &Path, models: &Path, map: &Path, out: &Path, extra: &[&str]) -> (std::process::Output, String, serde_json::Value) {
    let (poses, report, images, intrinsics) = (out.with_extension("txt"), out.with_extension("json"), scene.join("queries"), scene.join("queries_intrinsics.txt"));
    let mut args = vec![
        "query", "--map", s(map), "--images", s(&images), "--out", s(&poses), "--models", s(models), "--intrinsics", s(&intrinsics), "--report", s(&report), "--quiet",
    ];
    args.extend_from_slice(extra);
    let o = run("localizer", &args);
    let text = std::fs::read_to_string(&poses).unwrap_or_default();
    let json = std::fs::read(&report).ok().and_then(|b| serde_json::from_slice(&b).ok()).unwrap_or_default();
    (o, text, json)
}

fn extractors_of(map: &Path) -> Vec<String> {
    inspect(map)["build_config"]["extractors"].as_array().unwrap().iter().map(|e| e.as_str().unwrap().to_string()).collect()
}

/// A catalog with one more local-feature model (XFeat) gives a profile (accurate) exactly
/// the map and the poses it gave before; the fast profile asks for XFeat by name.
#[test]
fn adding_a_model_to_the_models_directory_changes_no_map_and_no_pose() {
    let dir = temp_dir("profiles-same");
    let scene = dir.path().join("scene");
    synthetic_scene(&scene, &["--seed", "3", "--mapping", "4", "--queries", "2", "--width", "320", "--height", "240", "--no-depth-preview"]);
    let (before, after) = (dir.path().join("models.db"), dir.path().join("models_xfeat.db"));
    for (models, map) in [(models(), &before), (xfeat_models(), &after)] {
        let o = build(&scene, &models, map, &["--max-image-size", "320", "--profile", "accurate"]);
        assert!(o.status.success(), "{}", stderr(&o));
        assert_eq!(extractors_of(map), ["r2d2", "disk"], "the accurate profile's extractors, with {}", models.display());
    }
    let poses = |map: &Path| {
        let out = dir.path().join(format!("{}_poses.txt", map.file_stem().unwrap().to_string_lossy()));
        assert!(run("mapper", &["export-poses", s(map), "--out", s(&out)]).status.success());
        std::fs::read_to_string(&out).unwrap()
    };
    assert_eq!(poses(&before), poses(&after));
    let (o1, q1, _) = query(&scene, &models(), &before, &dir.path().join("q_models"), &["--profile", "accurate"]);
    let (o2, q2, _) = query(&scene, &xfeat_models(), &after, &dir.path().join("q_models_xfeat"), &["--profile", "accurate"]);
    assert!(o1.status.success() && o2.status.success(), "{}\n{}", stderr(&o1), stderr(&o2));
    assert!(!q1.is_empty() && q1 == q2, "the queries' poses are byte-identical:\n{q1}\n{q2}");

    // The fast profile names XFeat: a models directory without it is refused, by name.
    let o = build(&scene, &models(), &dir.path().join("fast.db"), &["--profile", "fast"]);
    assert!(!o.status.success() && stderr(&o).contains("no xfeat model") && stderr(&o).contains("--features"), "{}", stderr(&o));
    assert!(!dir.path().join("fast.db").exists());
    // So does the standard profile (the default) ALIKED.
    let o = build(&scene, &xfeat_models(), &dir.path().join("standard.db"), &[]);
    assert!(!o.status.success() && stderr(&o).contains("standard profile") && stderr(&o).contains("no aliked-n16 model"), "{}", stderr(&o));
}

/// One map of XFeat and the model-free extractor: each query runs the extractors its
/// profile or `--features` asks for among the map's, VLAD retrieval runs the codebook's
/// extractor when the query's extractors do not include it, and each localizes.
#[test]
fn a_map_of_several_extractors_serves_each_profile_with_its_own() {
    let dir = temp_dir("profiles-mixed");
    let scene = dir.path().join("scene");
    synthetic_scene(&scene, &["--seed", "4", "--mapping", "8", "--queries", "3", "--no-depth-preview"]);
    let map = dir.path().join("mixed.db");
    // classic first: the VLAD codebook is over its descriptors.
    let o = build(&scene, &xfeat_models(), &map, &["--features", "classic,xfeat", "--profile", "fast"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(extractors_of(&map), ["classic", "xfeat"]);
    let truth = scene.join("queries_poses.txt");
    let recall = |poses: &str| {
        let file = dir.path().join("eval_poses.txt");
        std::fs::write(&file, poses).unwrap();
        let o = run("localizer", &["eval", "--poses", s(&file), "--gt", s(&truth), "--thresholds", "0.25,2", "--json"]);
        assert!(o.status.success(), "{}", stderr(&o));
        serde_json::from_slice::<serde_json::Value>(&o.stdout).unwrap()["recall"][0]["fraction"].as_f64().unwrap()
    };
    let ran = |report: &serde_json::Value, field: &str| -> Vec<String> {
        report[0][field].as_array().unwrap().iter().map(|v| v.as_str().or(v["name"].as_str()).unwrap().to_string()).collect()
    };

    let (o, poses, report) = query(&scene, &xfeat_models(), &map, &dir.path().join("fast"), &["--profile", "fast"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(ran(&report, "extractors"), ["xfeat"], "the fast profile's extractor");
    assert!(report[0]["timings_ms"]["net_classic"].is_number(), "classic runs for VLAD retrieval only: {}", report[0]["timings_ms"]);
    assert!(report[0]["counts"]["per_extractor"].get("classic").is_none(), "and its features are not matched");
    assert!(recall(&poses) >= 2.0 / 3.0, "fast queries of the mixed map:\n{poses}");

    let (o, poses, report) = query(&scene, &xfeat_models(), &map, &dir.path().join("classic"), &["--features", "classic"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(ran(&report, "extractors"), ["classic"]);
    assert!(report[0]["timings_ms"]["net_xfeat"].is_null(), "XFeat does not run");
    assert!(recall(&poses) >= 2.0 / 3.0, "classic queries of the mixed map:\n{poses}");

    // The accurate profile's extractors are not in this map: its own run, and naming the
    // profile says so.
    let (o, _, report) = query(&scene, &xfeat_models(), &map, &dir.path().join("accurate"), &["--profile", "accurate"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(ran(&report, "extractors"), ["classic", "xfeat"]);
    assert!(stderr(&o).contains("warning: profile accurate: the map holds none of the extractors r2d2, disk"), "{}", stderr(&o));

    let (o, _, _) = query(&scene, &xfeat_models(), &map, &dir.path().join("r2d2"), &["--features", "r2d2"]);
    assert!(!o.status.success() && stderr(&o).contains("--features names r2d2, which the map") && stderr(&o).contains("holds classic, xfeat"), "{}", stderr(&o));
}
