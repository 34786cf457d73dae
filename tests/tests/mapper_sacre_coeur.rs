//! `mapper build` on the real photos of ../shared/data/sacre_coeur with the real models of
//! the default (`standard`) profile, cameras unknown.

mod common;
use common::*;

#[test]
fn sacre_coeur_map_registers_the_images_and_labels_points_by_majority_vote() {
    let dir = temp_dir("sc");
    let out = dir.path().join("sacre_coeur.db");
    let o = run(
        "mapper",
        &["build", "--images", s(&sacre_coeur()), "--out", s(&out), "--models", s(&project_models()), "--quiet"],
    );
    assert!(o.status.success(), "build failed: {}", stderr(&o));
    let st = inspect(&out);
    assert!(st["registered_images"].as_u64().unwrap() >= 9, "{st}");
    // ALIKED n16 at 1024 px: 2,767 points measured (R2D2 + DISK made 3,000 and more).
    assert!(st["points3d"].as_u64().unwrap() >= 2000, "{st}");
    assert!(st["mean_reprojection_error_px"].as_f64().unwrap() <= 1.5, "{st}");
    assert_eq!(st["schema_version"], shared::bundle::SCHEMA_VERSION);
    assert_eq!(st["extractors"].as_object().unwrap().keys().collect::<Vec<_>>(), ["aliked-n16"], "{st}");
    assert_eq!(st["global_descriptor"]["kind"], "vlad");
    // The models used, whatever their order in the manifest, with the manifest's hashes.
    let manifest = shared::model_runtime::ModelCatalog::load(&project_models()).unwrap();
    let mut used: Vec<(String, String)> = st["models"].as_array().unwrap().iter().map(|m| (m["name"].as_str().unwrap().to_string(), m["task"].as_str().unwrap().to_string())).collect();
    used.sort();
    assert_eq!(
        used,
        vec![("aliked-n16".into(), "local_features".into()), ("espnet".into(), "semantic_segmentation".into()), ("pydnet".into(), "monocular_depth".into())]
    );
    for m in st["models"].as_array().unwrap() {
        let spec = manifest.get(m["name"].as_str().unwrap()).unwrap();
        assert_eq!(m["sha256"].as_str().unwrap(), spec.sha256.to_ascii_lowercase());
    }
    check_majority_votes(&out);
    check_network_calibration(&st);

    // Exports: the poses file has one line per registered image; the COLMAP text model
    // has as many points as the bundle.
    let poses = dir.path().join("poses.txt");
    assert!(run("mapper", &["export-poses", s(&out), "--out", s(&poses)]).status.success());
    let lines = std::fs::read_to_string(&poses).unwrap().lines().count() as u64;
    assert_eq!(lines, st["registered_images"].as_u64().unwrap());
    let model = dir.path().join("colmap");
    assert!(run("mapper", &["export-colmap", s(&out), "--out", s(&model)]).status.success());
    let pts = std::fs::read_to_string(model.join("points3D.txt")).unwrap().lines().filter(|l| !l.starts_with('#')).count() as u64;
    assert_eq!(pts, st["points3d"].as_u64().unwrap());
}

/// The map's measurement of its networks, as `inspect --json` shows it. espnet calls much
/// of the basilica "person": the map sees that class on its (static, multi-view) points
/// at about the rate of every other keypoint, so it is not a class that moves here.
fn check_network_calibration(st: &serde_json::Value) {
    let seg = &st["network_calibration"]["segmentation"];
    let agreement = seg["agreement_rate"].as_f64().unwrap();
    // Neither none nor all (0.31 measured with ALIKED at 1024 px and espnet at 512).
    assert!(agreement > 0.2 && agreement < 1.0, "{seg}");
    assert!(seg["tracks"].as_u64().unwrap() > 1000, "{seg}");
    let person = seg["dynamic_classes"].as_array().unwrap().iter().find(|d| d["name"] == "person").expect("person is a dynamic class");
    assert!(person["on_points"].as_u64().unwrap() > 500 && person["relative_rate"].as_f64().unwrap() > 0.5, "{person}");
    let confusion = st["segmentation_confusion"].as_array().unwrap();
    for row in confusion {
        let sum: f64 = row.as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).sum();
        assert!(sum == 0.0 || (sum - 1.0).abs() < 1e-9, "{row}");
    }
    let depth = &st["network_calibration"]["depth"];
    let rho = depth["median_rank_correlation"].as_f64().unwrap();
    assert!((-1.0..=1.0).contains(&rho), "{depth}");
    assert!(depth["rank_correlation"].as_array().unwrap().len() >= 9, "{depth}");
    let percentiles: Vec<f64> = depth["true_match_cost_percentiles"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
    assert_eq!(percentiles.len(), 101);
    assert!(percentiles.windows(2).all(|w| w[0] <= w[1]), "{percentiles:?}");
}

/// Each sampled point's label is the most frequent label of its observations' keypoints
/// (ties to the smaller id, unlabelled keypoints not voting) and its vote share is that
/// label's fraction of the track, read from the bundle's tables directly.
fn check_majority_votes(bundle: &std::path::Path) {
    let db = rusqlite::Connection::open_with_flags(bundle, rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY).unwrap();
    let keypoint_labels = |image: i64, extractor: i64| -> Vec<u8> {
        db.query_row("SELECT labels FROM keypoints WHERE image_id = ?1 AND extractor_id = ?2", [image, extractor], |r| r.get(0)).unwrap()
    };
    let mut labels_of: std::collections::HashMap<(i64, i64), Vec<u8>> = std::collections::HashMap::new();
    let points: Vec<(i64, i64, f64, i64)> = db
        .prepare("SELECT point_id, label, vote_share, num_observations FROM points3d WHERE point_id % 37 = 0")
        .unwrap()
        .query_map([], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?, r.get(3)?)))
        .unwrap()
        .map(Result::unwrap)
        .collect();
    assert!(points.len() > 50, "{} sampled points", points.len());
    let (mut mixed, mut checked) = (0, 0);
    for (pid, label, share, n) in points {
        let obs: Vec<(i64, i64, i64)> = db
            .prepare("SELECT image_id, extractor_id, keypoint_index FROM observations WHERE point_id = ?1")
            .unwrap()
            .query_map([pid], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?)))
            .unwrap()
            .map(Result::unwrap)
            .collect();
        assert_eq!(obs.len() as i64, n, "point {pid}");
        let mut votes = std::collections::BTreeMap::<u8, usize>::new();
        for (image, extractor, k) in &obs {
            let labels = labels_of.entry((*image, *extractor)).or_insert_with(|| keypoint_labels(*image, *extractor));
            let l = labels[*k as usize];
            if l != shared::semantics::UNLABELED {
                *votes.entry(l).or_default() += 1;
            }
        }
        let top = votes.values().copied().max().unwrap_or(0);
        let winner = votes.iter().find(|(_, &c)| c == top).map(|(&l, _)| l as i64).unwrap_or(255);
        assert_eq!(label, winner, "point {pid}: votes {votes:?}");
        assert!((share - top as f64 / n as f64).abs() < 1e-6, "point {pid}: share {share}, votes {votes:?} of {n}");
        mixed += (votes.len() > 1) as usize;
        checked += 1;
    }
    // The check means something only if some tracks disagree.
    assert!(mixed > 0, "none of the {checked} sampled tracks has more than one label");
}
