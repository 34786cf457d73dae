//! `mapper build` on bad input: clear messages, non-zero exits, nothing written or lost.

mod common;
use common::*;
use std::path::Path;

fn noise_png(path: &Path, seed: u32) {
    let mut state = seed.wrapping_mul(2654435761).wrapping_add(1);
    let img = image::RgbImage::from_fn(320, 240, |_, _| {
        state ^= state << 13;
        state ^= state >> 17;
        state ^= state << 5;
        image::Rgb([state as u8, (state >> 8) as u8, (state >> 16) as u8])
    });
    img.save(path).unwrap();
}

/// `dir/images` holding three noise images (seeds `first_seed`..+2).
fn noise_images(dir: &Path, first_seed: u32) -> std::path::PathBuf {
    let imgs = dir.join("images");
    std::fs::create_dir_all(&imgs).unwrap();
    for k in 0..3 {
        noise_png(&imgs.join(format!("noise{k}.png")), first_seed + k);
    }
    imgs
}

#[test]
fn missing_image_folder_is_one_clear_error_and_writes_nothing() {
    let dir = temp_dir("nofolder");
    let out = dir.path().join("map.db");
    let o = run("mapper", &["build", "--images", s(&dir.path().join("does-not-exist")), "--out", s(&out), "--quiet"]);
    assert!(!o.status.success());
    let e = stderr(&o);
    assert!(e.contains("does-not-exist") && e.contains("does not exist"), "{e}");
    assert!(!out.exists());
}

#[test]
fn missing_models_folder_is_one_clear_error() {
    let dir = temp_dir("nomodels");
    let imgs = noise_images(dir.path(), 0);
    let out = dir.path().join("map.db");
    let o = run("mapper", &["build", "--images", s(&imgs), "--out", s(&out), "--models", s(&dir.path().join("nomodels")), "--quiet"]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("models directory does not exist"), "{}", stderr(&o));
    assert!(!out.exists());
}

#[test]
fn unknown_extractor_names_the_choices() {
    let dir = temp_dir("badfeat");
    let o = run("mapper", &["build", "--images", s(&sacre_coeur()), "--out", s(&dir.path().join("m.db")), "--features", "sift", "--quiet"]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("unknown extractor 'sift'") && stderr(&o).contains("classic"), "{}", stderr(&o));
}

#[test]
fn images_that_do_not_overlap_end_with_a_clear_message_and_no_bundle() {
    let dir = temp_dir("noverlap");
    let imgs = noise_images(dir.path(), 10);
    let out = dir.path().join("map.db");
    let o = run("mapper", &["build", "--images", s(&imgs), "--out", s(&out), "--features", "classic", "--quiet"]);
    assert!(!o.status.success(), "a map of pure noise must fail");
    let e = stderr(&o);
    assert!(e.contains("no bundle was written"), "{e}");
    assert!(!out.exists());
    let leftovers: Vec<_> = std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name()).filter(|n| n.to_string_lossy().contains("partial")).collect();
    assert!(leftovers.is_empty(), "temporary files left: {leftovers:?}");
}

/// Pairs by pose need the poses: asked for without them, the build says so and writes
/// nothing.
#[test]
fn pairs_by_pose_without_poses_are_refused() {
    let dir = temp_dir("posepairs");
    let imgs = noise_images(dir.path(), 20);
    let out = dir.path().join("map.db");
    let o = run("mapper", &["build", "--images", s(&imgs), "--out", s(&out), "--features", "classic", "--pairs", "poses:2", "--quiet"]);
    assert!(!o.status.success() && stderr(&o).contains("pairs by poses need every image's pose"), "{}", stderr(&o));
    assert!(!out.exists());
}

#[test]
fn a_single_readable_image_is_not_a_map() {
    let dir = temp_dir("oneimage");
    let imgs = dir.path().join("images");
    std::fs::create_dir_all(&imgs).unwrap();
    noise_png(&imgs.join("a.png"), 1);
    std::fs::write(imgs.join("b.jpg"), b"not a jpeg at all").unwrap();
    std::fs::write(imgs.join("notes.txt"), b"hello").unwrap();
    let o = run("mapper", &["build", "--images", s(&imgs), "--out", s(&dir.path().join("m.db")), "--features", "classic"]);
    assert!(!o.status.success());
    let e = stderr(&o);
    assert!(e.contains("notes.txt"), "non-image files are listed: {e}");
    assert!(e.contains("b.jpg"), "the corrupt image is named: {e}");
    assert!(e.contains("only 1 readable images remain"), "{e}");
}

#[test]
fn missing_onnx_runtime_library_says_which_command_to_run() {
    let dir = temp_dir("noort");
    let o = std::process::Command::new(binary("mapper"))
        .args(["build", "--images", s(&sacre_coeur()), "--out", s(&dir.path().join("m.db")), "--models", s(&models()), "--features", "disk", "--profile", "accurate", "--quiet"])
        .env("SEMLOC_ORT_LIB", dir.path().join("libonnxruntime.so.missing"))
        .output()
        .unwrap();
    assert!(!o.status.success());
    let e = stderr(&o);
    assert!(e.contains("ONNX Runtime library not found") && e.contains("scripts/setup.sh"), "{e}");
    assert!(!dir.path().join("m.db").exists());
}

#[test]
fn model_file_that_does_not_match_its_hash_is_named() {
    let dir = temp_dir("badhash");
    let models = dir.path().join("models");
    std::fs::create_dir_all(&models).unwrap();
    std::fs::write(models.join("disk_depth.onnx"), b"truncated").unwrap();
    let manifest = std::fs::read_to_string(common::models().join("models.toml")).unwrap();
    std::fs::write(models.join("models.toml"), manifest).unwrap();
    let o = run("mapper", &["build", "--images", s(&sacre_coeur()), "--out", s(&dir.path().join("m.db")), "--models", s(&models), "--features", "disk", "--profile", "accurate", "--quiet"]);
    assert!(!o.status.success());
    let e = stderr(&o);
    assert!(e.contains("disk_depth.onnx") && e.contains("sha256"), "{e}");
}

#[test]
fn an_empty_extractor_list_is_refused_with_a_message() {
    let dir = temp_dir("nofeatures");
    for list in ["", ",", "classic,,classic"] {
        let o = run("mapper", &["build", "--images", s(&sacre_coeur()), "--out", s(&dir.path().join("m.db")), "--features", list, "--quiet"]);
        let e = stderr(&o);
        assert!(!o.status.success() && e.contains("--features") && !e.contains("panicked"), "--features '{list}': {e}");
    }
    assert!(!dir.path().join("m.db").exists());
}

#[test]
fn an_onnx_runtime_library_that_does_not_load_is_named_as_found() {
    let dir = temp_dir("badort");
    let lib = dir.path().join("libonnxruntime.so.1.32.0");
    std::fs::write(&lib, b"not a shared library").unwrap();
    let o = std::process::Command::new(binary("mapper"))
        .args(["build", "--images", s(&sacre_coeur()), "--out", s(&dir.path().join("m.db")), "--models", s(&models()), "--features", "disk", "--profile", "accurate", "--quiet"])
        .env("SEMLOC_ORT_LIB", &lib)
        .output()
        .unwrap();
    assert!(!o.status.success());
    let e = stderr(&o);
    assert!(e.contains("was found but cannot be loaded") && e.contains("libonnxruntime.so.1.32.0") && !e.contains("not found"), "{e}");
}

#[test]
fn featuremetric_keypoints_without_known_poses_are_refused_before_any_network_runs() {
    let dir = temp_dir("featuremetric");
    let imgs = dir.path().join("images");
    std::fs::create_dir_all(&imgs).unwrap();
    noise_png(&imgs.join("a.png"), 1);
    noise_png(&imgs.join("b.png"), 2);
    let out = dir.path().join("m.db");
    let o = run("mapper", &["build", "--images", s(&imgs), "--out", s(&out), "--features", "classic", "--featuremetric"]);
    assert!(!o.status.success());
    let e = stderr(&o);
    assert!(e.contains("--featuremetric") && e.contains("--poses") && !e.contains("features:"), "{e}");
    assert!(!out.exists());
}
