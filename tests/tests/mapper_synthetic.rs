//! `mapper build --poses` on the synthetic scene of data_samples: points triangulated at
//! the surveyed poses agree with the scene's ground-truth depth.

mod common;
use common::*;
use shared::bundle::MapBundle;
use shared::camera::read_intrinsics;
use shared::geometry::read_poses;

use shared::evaluation::median;

#[test]
fn points_triangulated_at_known_poses_match_the_ground_truth() {
    let dir = temp_dir("synthetic");
    let scene = dir.path().join("scene");
    synthetic_scene(&scene, &["--seed", "7", "--no-depth-preview"]);
    let out = dir.path().join("scene.db");
    let o = run(
        "mapper",
        &[
            "build", "--images", s(&scene.join("mapping")), "--out", s(&out), "--features", "classic",
            "--intrinsics", s(&scene.join("intrinsics.txt")), "--poses", s(&scene.join("mapping_poses.txt")), "--quiet",
            "--report", s(&dir.path().join("build.json")),
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let bundle = MapBundle::open(&out).unwrap();
    // The build report agrees with the bundle and times every stage.
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.path().join("build.json")).unwrap()).unwrap();
    assert_eq!(report["points3d"].as_u64().unwrap() as usize, bundle.points.len(), "{report}");
    for stage in ["features", "matching", "COLMAP", "write bundle"] {
        assert!(report["stage_seconds"][stage].as_f64().is_some_and(|t| t >= 0.0), "stage {stage} missing: {report}");
    }
    let poses = read_poses(&scene.join("mapping_poses.txt")).unwrap();
    let intrinsics = read_intrinsics(&scene.join("intrinsics.txt")).unwrap();
    assert_eq!(bundle.images.iter().filter(|i| i.pose.is_some()).count(), poses.len(), "every surveyed image keeps its pose");
    assert!(bundle.points.len() > 1000, "{} points", bundle.points.len());

    // Ground truth for each point: its first observation back-projected with the true depth.
    let mut errors = Vec::new();
    let mut depths = Vec::new();
    let mut first_obs = vec![None; bundle.points.len()];
    for o in &bundle.observations {
        first_obs[o.point_id as usize].get_or_insert(*o);
    }
    let mut depth_cache = std::collections::HashMap::new();
    for (p, obs) in bundle.points.iter().zip(first_obs) {
        let o = obs.expect("every point has an observation");
        let im = &bundle.images[o.image as usize];
        let kp = bundle.features[o.image as usize][o.extractor as usize].features.keypoints[o.keypoint as usize];
        let cam = &intrinsics[&im.name];
        let stem = im.name.trim_end_matches(".png");
        let depth: &Vec<f32> = depth_cache.entry(stem.to_string()).or_insert_with(|| {
            std::fs::read(scene.join("depth").join(format!("{stem}.bin"))).unwrap().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
        });
        let (px, py) = (kp.x.round() as usize, kp.y.round() as usize);
        let z = depth[py.min(cam.height as usize - 1) * cam.width as usize + px.min(cam.width as usize - 1)] as f64;
        if !z.is_finite() {
            continue;
        }
        let ray = cam.unproject(kp.x as f64, kp.y as f64);
        let x_cam = nalgebra::Vector3::new(ray.x * z, ray.y * z, z);
        let pose = &poses[&im.name];
        let x_world = pose.inverse().transform(&x_cam);
        errors.push((x_world - p.xyz).norm());
        depths.push(z);
    }
    let (median_error, median_depth) = (median(errors), median(depths));
    println!("median point error {median_error:.4} m, median depth {median_depth:.2} m ({:.2}%)", 100.0 * median_error / median_depth);
    assert!(median_error <= 0.01 * median_depth, "median error {median_error} m vs median depth {median_depth} m");
}

#[test]
fn corrupt_images_and_other_files_are_listed_and_the_build_goes_on() {
    let dir = temp_dir("corrupt");
    let scene = dir.path().join("scene");
    synthetic_scene(&scene, &["--seed", "3", "--mapping", "6", "--queries", "1", "--no-depth-preview"]);
    let imgs = scene.join("mapping");
    std::fs::write(imgs.join("broken.png"), b"\x89PNG\r\n\x1a\n but then nothing").unwrap();
    std::fs::write(imgs.join("README.txt"), b"survey notes").unwrap();
    // The first 5,000 bytes of a real photo: a JPEG that decodes, but only in part.
    let photo = std::fs::read_dir(sacre_coeur()).unwrap().map(|e| e.unwrap().path()).min().unwrap();
    std::fs::write(imgs.join("truncated.jpg"), &std::fs::read(&photo).unwrap()[..5000]).unwrap();
    let out = dir.path().join("m.db");
    let intrinsics = scene.join("intrinsics.txt");
    let build = |quiet: bool| {
        let mut args = vec!["build", "--images", s(&imgs), "--out", s(&out), "--features", "classic", "--intrinsics", s(&intrinsics)];
        if quiet {
            args.push("--quiet");
        }
        run("mapper", &args)
    };
    let o = build(false);
    let e = stderr(&o);
    assert!(o.status.success(), "{e}");
    assert!(e.contains("not images: README.txt"), "{e}");
    assert!(e.contains("broken.png") && e.contains("corrupt"), "{e}");
    assert!(e.contains("truncated.jpg") && e.contains("truncated)"), "{e}");
    // The SfM helper's progress reaches the user (one line each, stderr not being a terminal).
    assert!(e.contains("COLMAP: pycolmap") && e.contains("COLMAP: done in"), "{e}");
    // --quiet silences progress, not lost input.
    let quiet = stderr(&build(true));
    assert!(quiet.contains("truncated.jpg") && quiet.contains("broken.png") && !quiet.contains("README.txt"), "{quiet}");
    let st = inspect(&out);
    assert_eq!(st["images"], 6, "neither the corrupt nor the truncated image is in the map");
    assert!(st["registered_images"].as_u64().unwrap() >= 5, "{st}");
}

#[test]
fn a_result_left_in_a_reused_work_folder_is_never_taken_for_a_new_one() {
    let dir = temp_dir("stale");
    let scene = dir.path().join("scene");
    synthetic_scene(&scene, &["--seed", "4", "--mapping", "5", "--queries", "1", "--no-depth-preview"]);
    let (work, out) = (dir.path().join("work"), dir.path().join("m.db"));
    let (mapping, intrinsics, poses) = (scene.join("mapping"), scene.join("intrinsics.txt"), scene.join("mapping_poses.txt"));
    let args = ["build", "--images", s(&mapping), "--out", s(&out), "--features", "classic", "--intrinsics", s(&intrinsics), "--poses", s(&poses), "--keep-work", s(&work), "--quiet"];
    let o = run("mapper", &args);
    assert!(o.status.success() && work.join("sfm_output.json").is_file(), "{}", stderr(&o));
    std::fs::remove_file(&out).unwrap();
    // The same folder again, with a helper that dies before writing anything.
    let o = std::process::Command::new(binary("mapper")).args(args).env("SEMLOC_PYTHON", "/bin/false").output().unwrap();
    let e = stderr(&o);
    assert!(!o.status.success() && e.contains("without a result of this run") && e.contains("no bundle was written"), "{e}");
    assert!(!out.exists(), "a bundle was written from the old result");
}
