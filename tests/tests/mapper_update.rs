//! `mapper update` on the synthetic street: a map of 8 of its views at their true poses,
//! updated with the 4 others; then an image removed; and requests that must be refused
//! with the map left byte-identical.

mod common;
use common::*;

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use shared::bundle::{LineageOperation, MapBundle};
use shared::geometry::read_poses;

/// (image name, extractor, keypoint) of every observation of each point.
fn tracks(b: &MapBundle) -> BTreeMap<BTreeSet<(String, u32, u32)>, usize> {
    let mut t: Vec<BTreeSet<(String, u32, u32)>> = vec![BTreeSet::new(); b.points.len()];
    for o in &b.observations {
        t[o.point_id as usize].insert((b.images[o.image as usize].name.clone(), o.extractor, o.keypoint));
    }
    t.into_iter().enumerate().map(|(i, k)| (k, i)).collect()
}

fn copy_images(from: &Path, to: &Path, names: &[String]) {
    std::fs::create_dir_all(to).unwrap();
    for n in names {
        std::fs::copy(from.join(n), to.join(n)).unwrap();
    }
}

#[test]
fn an_update_registers_new_views_without_moving_the_map_and_removes_images() {
    let dir = temp_dir("update");
    let scene = dir.path().join("scene");
    synthetic_scene(&scene, &["--seed", "7", "--no-depth-preview"]);
    let mut names: Vec<String> = std::fs::read_dir(scene.join("mapping")).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    names.sort();
    let (old_names, new_names) = names.split_at(8);
    let (old_dir, new_dir) = (dir.path().join("survey1"), dir.path().join("survey2"));
    copy_images(&scene.join("mapping"), &old_dir, old_names);
    copy_images(&scene.join("mapping"), &new_dir, new_names);
    let intrinsics = scene.join("intrinsics.txt");
    let map = dir.path().join("map.db");
    let build = |map: &Path, pairs: &str| {
        let o = run("mapper", &["build", "--images", s(&old_dir), "--out", s(map), "--features", "classic", "--intrinsics", s(&intrinsics), "--poses", s(&scene.join("mapping_poses.txt")), "--pairs", pairs, "--quiet"]);
        assert!(o.status.success(), "{}", stderr(&o));
    };
    build(&map, "exhaustive");
    let original = std::fs::read(&map).unwrap();

    let updated = dir.path().join("updated.db");
    let report = dir.path().join("update.json");
    let o = run("mapper", &["update", s(&map), "--add", s(&new_dir), "--intrinsics", s(&intrinsics), "--out", s(&updated), "--report", s(&report)]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = stderr(&o);
    println!("{text}");
    assert!(text.contains("8 of 8 feature sets of the map's images from the cache"), "{text}");
    assert_eq!(std::fs::read(&map).unwrap(), original, "--out leaves the map as it was");
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    // Exhaustive pairs of 12 images are 66; only the 38 with a new image are matched.
    assert_eq!(report["pairs_matched"], 38, "{report}");
    assert_eq!(report["images_not_registered"].as_array().unwrap().len(), 0, "{report}");

    let (before, after) = (MapBundle::open(&map).unwrap(), MapBundle::open(&updated).unwrap());
    for (a, b) in before.images.iter().zip(&after.images) {
        assert_eq!(a.name, b.name);
        assert_eq!(a.pose, b.pose, "{}: a kept image's pose is the map's, bit for bit", a.name);
    }
    // Points whose tracks the new images did not touch keep their coordinates exactly.
    let (old_tracks, new_tracks) = (tracks(&before), tracks(&after));
    let mut same = 0;
    for (track, &i) in &old_tracks {
        if let Some(&j) = new_tracks.get(track) {
            assert_eq!(before.points[i].xyz, after.points[j].xyz);
            same += 1;
        }
    }
    println!("{same} of {} points of the map kept as they were; {} points after", before.points.len(), after.points.len());
    assert!(same > before.points.len() / 2 && after.points.len() > before.points.len(), "{same}");
    // The new views land where the survey put them.
    let truth = read_poses(&scene.join("mapping_poses.txt")).unwrap();
    for im in &after.images[8..] {
        let pose = im.pose.unwrap_or_else(|| panic!("{} was not registered", im.name));
        let (dp, dr) = (pose.position_error(&truth[&im.name]), pose.rotation_error_deg(&truth[&im.name]));
        println!("{}: {dp:.4} m, {dr:.3} deg from the survey", im.name);
        assert!(dp < 0.1 && dr < 1.0, "{}: {dp} m, {dr} deg", im.name);
    }
    let step = after.lineage.last().unwrap();
    assert_eq!(step.operation, LineageOperation::Update);
    assert_eq!(step.parent_sha256.as_deref(), Some(shared::files::sha256_of_file(&map).unwrap().as_str()));
    assert_eq!(step.images_added, new_names);

    // Removing an image in place retires the points only it (and one other image) saw;
    // the rest of the map does not move. Its images come from both surveys' folders.
    let o = run("mapper", &["update", s(&updated), "--remove", &names[0], "--quiet"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let removed = MapBundle::open(&updated).unwrap();
    assert_eq!(removed.images.len(), 11);
    assert!(removed.images.iter().all(|im| im.name != names[0]));
    for im in &removed.images {
        assert_eq!(Some(im.pose), after.images.iter().find(|a| a.name == im.name).map(|a| a.pose));
    }
    assert!(removed.points.len() < after.points.len());
    assert_eq!(removed.lineage.last().unwrap().images_removed, [names[0].clone()]);
    let o = run("mapper", &["inspect", s(&updated)]);
    assert!(stdout(&o).contains("removed: map_000.png") && stdout(&o).contains("4 images added"), "{}", stdout(&o));

    // Refused, with the map byte-identical: removing every image, an unknown name, adding
    // an image under a name the map has.
    let kept = std::fs::read(&updated).unwrap();
    let mut all: Vec<&str> = vec!["update", s(&updated), "--remove"];
    all.extend(removed.images.iter().map(|im| im.name.as_str()));
    for (args, why) in [
        (all, "removes all 11 images"),
        (vec!["update", s(&updated), "--remove", "nope.png"], "nope.png: not images of the map"),
        (vec!["update", s(&updated), "--add", s(&new_dir)], "already in the map"),
    ] {
        let o = run("mapper", &args);
        assert!(!o.status.success() && stderr(&o).contains(why) && stderr(&o).contains("not changed"), "{why}: {}", stderr(&o));
        assert_eq!(std::fs::read(&updated).unwrap(), kept);
    }

    // With pairs by retrieval, some map images have no pair with a new image (COLMAP once
    // failed to continue a model with such images); the update still holds the map.
    let map3 = dir.path().join("map3.db");
    build(&map3, "retrieval:3");
    let report3 = dir.path().join("update3.json");
    let o = run("mapper", &["update", s(&map3), "--add", s(&new_dir), "--intrinsics", s(&intrinsics), "--out", s(&dir.path().join("updated3.db")), "--report", s(&report3), "--quiet"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let report3: serde_json::Value = serde_json::from_slice(&std::fs::read(&report3).unwrap()).unwrap();
    assert!(report3["map_images_paired"].as_u64().unwrap() < 8 && report3["images_not_registered"].as_array().unwrap().is_empty(), "{report3}");
    let (before3, after3) = (MapBundle::open(&map3).unwrap(), MapBundle::open(&dir.path().join("updated3.db")).unwrap());
    assert!(before3.images.iter().zip(&after3.images).all(|(a, b)| a.pose == b.pose));
}

#[test]
fn an_update_with_photos_of_another_place_leaves_the_map_unchanged() {
    let dir = temp_dir("update-elsewhere");
    let scene = dir.path().join("scene");
    synthetic_scene(&scene, &["--seed", "7", "--no-depth-preview", "--mapping", "6"]);
    let map = dir.path().join("map.db");
    let o = run("mapper", &["build", "--images", s(&scene.join("mapping")), "--out", s(&map), "--features", "classic", "--intrinsics", s(&scene.join("intrinsics.txt")), "--poses", s(&scene.join("mapping_poses.txt")), "--quiet"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let original = std::fs::read(&map).unwrap();
    let mut photos: Vec<String> = std::fs::read_dir(sacre_coeur()).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).filter(|n| n.ends_with(".jpg")).collect();
    photos.sort();
    let elsewhere = dir.path().join("elsewhere");
    // Two photos: with four, COLMAP spent 113 s (against 42 s) registering them among
    // themselves, which is what this test must see refused.
    copy_images(&sacre_coeur(), &elsewhere, &photos[..2]);
    let o = run("mapper", &["update", s(&map), "--add", s(&elsewhere), "--quiet"]);
    let e = stderr(&o);
    assert!(!o.status.success() && e.contains("none of the 2 new images could be registered") && e.contains("not changed"), "{e}");
    assert_eq!(std::fs::read(&map).unwrap(), original);
}

#[test]
fn a_later_survey_with_repainted_facades_and_moved_cars_registers_into_the_map() {
    let dir = temp_dir("update-survey2");
    let (first, second) = (dir.path().join("survey1"), dir.path().join("survey2"));
    synthetic_scene(&first, &["--seed", "7", "--no-depth-preview"]);
    synthetic_scene(&second, &["--seed", "7", "--survey", "2", "--no-depth-preview"]);
    let map = dir.path().join("map.db");
    let o = run("mapper", &["build", "--images", s(&first.join("mapping")), "--out", s(&map), "--features", "classic", "--intrinsics", s(&first.join("intrinsics.txt")), "--poses", s(&first.join("mapping_poses.txt")), "--quiet"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let updated = dir.path().join("updated.db");
    let o = run("mapper", &["update", s(&map), "--add", s(&second.join("mapping")), "--intrinsics", s(&second.join("intrinsics.txt")), "--out", s(&updated), "--quiet"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let (before, after) = (MapBundle::open(&map).unwrap(), MapBundle::open(&updated).unwrap());
    assert!(before.images.iter().zip(&after.images).all(|(a, b)| a.pose == b.pose), "the map did not move");
    let truth = read_poses(&second.join("mapping_poses.txt")).unwrap();
    assert_eq!(after.images.len(), before.images.len() + truth.len());
    for im in &after.images[before.images.len()..] {
        let pose = im.pose.unwrap_or_else(|| panic!("{} was not registered", im.name));
        let (dp, dr) = (pose.position_error(&truth[&im.name]), pose.rotation_error_deg(&truth[&im.name]));
        println!("{}: {dp:.4} m, {dr:.3} deg from the survey", im.name);
        assert!(dp < 0.1 && dr < 1.0, "{}: {dp} m, {dr} deg", im.name);
    }

    // With the second survey's poses, the new images are placed at them as given and
    // the points triangulated there; the map's own points keep their tracks or grow.
    let at_poses = dir.path().join("at_poses.db");
    let report = dir.path().join("at_poses.json");
    let poses = second.join("mapping_poses.txt");
    let o = run("mapper", &["update", s(&map), "--add", s(&second.join("mapping")), "--intrinsics", s(&second.join("intrinsics.txt")), "--poses", s(&poses), "--out", s(&at_poses), "--report", s(&report), "--quiet"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let placed = MapBundle::open(&at_poses).unwrap();
    assert!(before.images.iter().zip(&placed.images).all(|(a, b)| a.pose == b.pose), "the map did not move");
    for im in &placed.images[before.images.len()..] {
        let pose = im.pose.unwrap_or_else(|| panic!("{} was not placed", im.name));
        let (dp, dr) = (pose.position_error(&truth[&im.name]), pose.rotation_error_deg(&truth[&im.name]));
        assert!(dp < 1e-9 && dr < 1e-6, "{} is {dp} m, {dr} deg from its given pose", im.name);
    }
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    println!("at the given poses: {}", report["held"]);
    assert!(report["held"]["points_kept"].as_u64().unwrap() > 0 && report["held"]["points_changed"].as_u64().unwrap() > 0, "{report}");
    assert!(placed.points.len() > before.points.len());

    // A new image without a pose is refused before anything is done.
    let partial = dir.path().join("partial_poses.txt");
    let text = std::fs::read_to_string(&poses).unwrap();
    std::fs::write(&partial, text.lines().skip(1).collect::<Vec<_>>().join("\n")).unwrap();
    let original = std::fs::read(&map).unwrap();
    let o = run("mapper", &["update", s(&map), "--add", s(&second.join("mapping")), "--intrinsics", s(&second.join("intrinsics.txt")), "--poses", s(&partial), "--quiet"]);
    let e = stderr(&o);
    assert!(!o.status.success() && e.contains("1 new images have no pose in"), "{e}");
    assert_eq!(std::fs::read(&map).unwrap(), original);
}
