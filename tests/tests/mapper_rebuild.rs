//! Regenerating maps: an interrupted build leaves an existing bundle untouched, and a
//! rebuild after adding an image extracts features for the new image only.

mod common;
use common::*;
use std::process::Command;
use std::time::Duration;

fn copy_images(to: &std::path::Path, count: usize) {
    std::fs::create_dir_all(to).unwrap();
    let mut all: Vec<_> = std::fs::read_dir(sacre_coeur()).unwrap().map(|e| e.unwrap().path()).collect();
    all.sort();
    for p in all.iter().take(count) {
        std::fs::copy(p, to.join(p.file_name().unwrap())).unwrap();
    }
}

#[test]
fn killing_a_build_halfway_leaves_the_existing_bundle_unchanged() {
    let dir = TempDir::new("kill");
    let out = dir.join("map.db");
    let first = run("mapper", &["build", "--images", s(&sacre_coeur()), "--out", s(&out), "--features", "classic", "--quiet"]);
    assert!(first.status.success(), "{}", stderr(&first));
    let before = std::fs::read(&out).unwrap();

    // A second build into the same file, killed during feature extraction.
    let mut child = Command::new(binary("mapper"))
        .args(["build", "--images", s(&sacre_coeur()), "--out", s(&out), "--features", "classic", "--max-keypoints", "1500", "--cache", s(&dir.join("other-cache.sqlite")), "--quiet"])
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_millis(1500));
    assert!(child.try_wait().unwrap().is_none(), "the build finished before it could be interrupted");
    child.kill().unwrap();
    child.wait().unwrap();
    assert_eq!(std::fs::read(&out).unwrap(), before, "the existing bundle changed");
    assert_eq!(inspect(&out)["extractors"]["classic"], 40960);
}

#[test]
fn rebuilding_after_adding_an_image_extracts_only_the_new_one() {
    let dir = TempDir::new("cache");
    let imgs = dir.join("images");
    copy_images(&imgs, 3);
    let args = |out: &str| vec!["build".to_string(), "--images".into(), s(&imgs).into(), "--out".into(), s(&dir.join(out)).into(), "--features".into(), "classic".into()];
    let a: Vec<String> = args("a.db");
    let o = run("mapper", &a.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(stderr(&o).contains("(0 of 3 feature sets from the cache"), "{}", stderr(&o));
    copy_images(&imgs, 4);
    let b: Vec<String> = args("b.db");
    let o = run("mapper", &b.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(stderr(&o).contains("(3 of 4 feature sets from the cache"), "{}", stderr(&o));
}
