//! Regenerating maps: an interrupted build leaves an existing bundle untouched, and a
//! rebuild after adding an image extracts features for the new image only.

mod common;
use common::*;
use std::io::BufRead;
use std::process::{Command, Stdio};

/// The first `count` images of `from` (in name order) copied into `to`.
fn copy_images(from: &std::path::Path, to: &std::path::Path, count: usize) {
    std::fs::create_dir_all(to).unwrap();
    let mut all: Vec<_> = std::fs::read_dir(from).unwrap().map(|e| e.unwrap().path()).collect();
    all.sort();
    for p in all.iter().take(count) {
        std::fs::copy(p, to.join(p.file_name().unwrap())).unwrap();
    }
}

#[test]
fn killing_a_build_halfway_leaves_the_existing_bundle_unchanged() {
    let dir = temp_dir("kill");
    let out = dir.path().join("map.db");
    let first = run("mapper", &["build", "--images", s(&sacre_coeur()), "--out", s(&out), "--features", "classic", "--quiet"]);
    assert!(first.status.success(), "{}", stderr(&first));
    let before = std::fs::read(&out).unwrap();

    // A second build into the same file, killed when it reports that it starts mapping
    // (after loading its models, before the first image's features).
    let mut child = Command::new(binary("mapper"))
        .args(["build", "--images", s(&sacre_coeur()), "--out", s(&out), "--features", "classic", "--max-keypoints", "1500", "--cache", s(&dir.path().join("other-cache.sqlite"))])
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let stderr = std::io::BufReader::new(child.stderr.take().unwrap());
    let first_progress = stderr.lines().map(Result::unwrap).find(|l| l.starts_with("mapping "));
    assert!(first_progress.is_some(), "the build never reported its start");
    child.kill().unwrap();
    let status = child.wait().unwrap();
    assert!(!status.success(), "the build was killed, not finished: {status}");
    assert_eq!(std::fs::read(&out).unwrap(), before, "the existing bundle changed");
    assert_eq!(inspect(&out)["extractors"]["classic"], 40960);
}

#[test]
fn rebuilding_after_adding_an_image_extracts_only_the_new_one() {
    let dir = temp_dir("cache");
    // The synthetic scene at its surveyed poses, so that 3 images already make a map.
    let scene = dir.path().join("scene");
    synthetic_scene(&scene, &["--seed", "9", "--mapping", "5", "--queries", "1", "--no-depth-preview"]);
    let imgs = dir.path().join("images");
    let (intrinsics, poses) = (scene.join("intrinsics.txt"), scene.join("mapping_poses.txt"));
    let build = |out: &str| {
        let out = dir.path().join(out);
        run("mapper", &["build", "--images", s(&imgs), "--out", s(&out), "--features", "classic", "--intrinsics", s(&intrinsics), "--poses", s(&poses)])
    };
    copy_images(&scene.join("mapping"), &imgs, 3);
    let o = build("a.db");
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("(0 of 3 feature sets from the cache"), "{}", stderr(&o));
    copy_images(&scene.join("mapping"), &imgs, 4);
    let o = build("b.db");
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("(3 of 4 feature sets from the cache"), "{}", stderr(&o));
    assert_eq!(inspect(&dir.path().join("b.db"))["images"], 4);
}
