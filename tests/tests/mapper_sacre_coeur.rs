//! `mapper build` on the real photos of ../shared/data/sacre_coeur with the real models.

mod common;
use common::*;

#[test]
fn sacre_coeur_map_registers_the_images_and_labels_every_point() {
    let dir = TempDir::new("sc");
    let out = dir.join("sacre_coeur.db");
    let o = run(
        "mapper",
        &["build", "--images", s(&sacre_coeur()), "--out", s(&out), "--models", s(&models()), "--features", "r2d2,disk", "--quiet"],
    );
    assert!(o.status.success(), "build failed: {}", stderr(&o));
    let st = inspect(&out);
    assert!(st["registered_images"].as_u64().unwrap() >= 9, "{st}");
    assert!(st["points3d"].as_u64().unwrap() >= 3000, "{st}");
    assert!(st["mean_reprojection_error_px"].as_f64().unwrap() <= 1.5, "{st}");
    assert_eq!(st["labeled_points_fraction"].as_f64().unwrap(), 1.0, "{st}");
    assert_eq!(st["schema_version"], 1);
    assert_eq!(st["extractors"].as_object().unwrap().len(), 2);
    assert_eq!(st["global_descriptor"]["kind"], "vlad");
    let models: Vec<&str> = st["models"].as_array().unwrap().iter().map(|m| m["name"].as_str().unwrap()).collect();
    assert_eq!(models, vec!["r2d2", "disk", "espnet"]);

    // Exports: the poses file has one line per registered image; the COLMAP text model
    // has as many points as the bundle.
    let poses = dir.join("poses.txt");
    assert!(run("mapper", &["export-poses", s(&out), "--out", s(&poses)]).status.success());
    let lines = std::fs::read_to_string(&poses).unwrap().lines().count() as u64;
    assert_eq!(lines, st["registered_images"].as_u64().unwrap());
    let model = dir.join("colmap");
    assert!(run("mapper", &["export-colmap", s(&out), "--out", s(&model)]).status.success());
    let pts = std::fs::read_to_string(model.join("points3D.txt")).unwrap().lines().filter(|l| !l.starts_with('#')).count() as u64;
    assert_eq!(pts, st["points3d"].as_u64().unwrap());
}
