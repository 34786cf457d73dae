//! What changed, end to end on the synthetic street: a map of the first survey (at its
//! surveyed poses, the toolkit's default networks), updated with a second survey in
//! which facades were repainted and cars moved (`make-scene --survey 2`). The update's
//! change report must name every repainted facade and no unchanged one (`change-audit`
//! against the scene's ground truth), with a picture per changed view; `mapper changes`
//! on the two bundles must give the same report; and comparisons that mean nothing are
//! refused.

mod common;
use common::*;

#[test]
fn the_repainted_facades_of_a_later_survey_are_reported_and_no_unchanged_one() {
    let dir = temp_dir("changes");
    let (first, second) = (dir.path().join("survey1"), dir.path().join("survey2"));
    synthetic_scene(&first, &["--seed", "7", "--no-depth-preview"]);
    synthetic_scene(&second, &["--seed", "7", "--survey", "2", "--no-depth-preview"]);
    let (map, updated, cache) = (dir.path().join("map.db"), dir.path().join("updated.db"), dir.path().join("cache.db"));
    let models = project_models();
    let o = run(
        "mapper",
        &["build", "--images", s(&first.join("mapping")), "--out", s(&map), "--models", s(&models), "--intrinsics", s(&first.join("intrinsics.txt")), "--poses", s(&first.join("mapping_poses.txt")), "--cache", s(&cache), "--quiet"],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let changes = dir.path().join("changes");
    let report = dir.path().join("update.json");
    let o = run(
        "mapper",
        &["update", s(&map), "--add", s(&second.join("mapping")), "--intrinsics", s(&second.join("intrinsics.txt")), "--models", s(&models), "--out", s(&updated), "--cache", s(&cache), "--changes", s(&changes), "--report", s(&report)],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    println!("{}", stderr(&o));

    let audit = run("change-audit", &["--map", s(&map), "--changes", s(&changes.join("changes.json")), "--scene", s(&second)]);
    assert!(audit.status.success(), "{}", stderr(&audit));
    let table = stdout(&audit);
    println!("{table}");
    let truth: serde_json::Value = serde_json::from_slice(&std::fs::read(second.join("changes.json")).unwrap()).unwrap();
    let repainted = truth["changes"].as_array().unwrap().len();
    assert!(repainted >= 1, "the second survey repaints a facade");
    assert!(table.contains(&format!("changed facades reported: {repainted} of {repainted} (0 missed, 0 not judged)")), "{table}");
    assert!(table.contains("unchanged facades reported: 0 of"), "{table}");

    // A picture per changed view, and the update's report names them.
    let json: serde_json::Value = serde_json::from_slice(&std::fs::read(changes.join("changes.json")).unwrap()).unwrap();
    let changed: Vec<&str> = json["views"].as_array().unwrap().iter().filter(|v| v["changed"] == true).map(|v| v["name"].as_str().unwrap()).collect();
    assert!(!changed.is_empty(), "{json}");
    for name in &changed {
        let picture = changes.join(format!("{}_changes.png", name.trim_end_matches(".png")));
        assert!(picture.is_file(), "{} is missing", picture.display());
    }
    let update: serde_json::Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    assert_eq!(update["changed_views"].as_array().unwrap().len(), changed.len(), "{update}");

    // `mapper changes` on the two bundles gives the same report.
    let o = run("mapper", &["changes", s(&map), s(&updated), "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let again: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(again["areas"], json["areas"]);
    assert_eq!(again["point_ids"], json["point_ids"]);

    // Nothing new to compare with.
    let o = run("mapper", &["changes", s(&map), s(&map)]);
    assert!(!o.status.success() && stderr(&o).contains("no registered image that the old one lacks"), "{}", stderr(&o));
}

#[test]
fn maps_in_different_frames_are_not_compared() {
    let dir = temp_dir("changes-frames");
    let scene = dir.path().join("scene");
    synthetic_scene(&scene, &["--seed", "7", "--no-depth-preview"]);
    // The same images at their surveyed poses and by SfM (a frame of its own).
    let (surveyed, sfm) = (dir.path().join("surveyed.db"), dir.path().join("sfm.db"));
    let (images, intrinsics, poses_file) = (scene.join("mapping"), scene.join("intrinsics.txt"), scene.join("mapping_poses.txt"));
    for (out, poses) in [(&surveyed, true), (&sfm, false)] {
        let mut args = vec!["build", "--images", s(&images), "--out", s(out), "--features", "classic", "--intrinsics", s(&intrinsics), "--quiet"];
        if poses {
            args.extend(["--poses", s(&poses_file)]);
        }
        let o = run("mapper", &args);
        assert!(o.status.success(), "{}", stderr(&o));
    }
    let o = run("mapper", &["changes", s(&surveyed), s(&sfm)]);
    let e = stderr(&o);
    assert!(!o.status.success() && e.contains("not in one frame") && e.contains("mapper align"), "{e}");
}
