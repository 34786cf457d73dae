//! Damaged input, fuzz style: copies of a real bundle with rows deleted, blobs truncated,
//! ids changed to values no row has, and the file cut short, each opened by `mapper
//! inspect` (with and without `--check`) and `localizer query`; and random bytes as an image, an intrinsics file and a
//! poses file. Every one must end in an error that names what is wrong and a non-zero
//! exit, never a panic.

mod common;
use common::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rusqlite::Connection;
use std::path::Path;

/// Mutations of each kind, each on a fresh copy of the bundle.
const MUTATIONS_PER_KIND: usize = 12;

const TABLES: [&str; 12] = ["metadata", "labels", "cameras", "extractors", "images", "keypoints", "descriptors", "points3d", "observations", "global_descriptors", "codebook", "retrieval_codes"];

const BLOB_COLUMNS: [(&str, &str); 11] = [
    ("cameras", "params"),
    ("keypoints", "xy"),
    ("keypoints", "scale"),
    ("keypoints", "scores"),
    ("keypoints", "labels"),
    ("keypoints", "point_ids"),
    ("descriptors", "data"),
    ("global_descriptors", "data"),
    ("codebook", "data"),
    ("codebook", "data"),
    ("retrieval_codes", "data"),
];

const ID_COLUMNS: [(&str, &str); 16] = [
    ("labels", "label_id"),
    ("cameras", "camera_id"),
    ("extractors", "extractor_id"),
    ("images", "image_id"),
    ("images", "camera_id"),
    ("keypoints", "image_id"),
    ("keypoints", "extractor_id"),
    ("descriptors", "image_id"),
    ("descriptors", "extractor_id"),
    ("points3d", "point_id"),
    ("observations", "point_id"),
    ("observations", "image_id"),
    ("observations", "extractor_id"),
    ("observations", "keypoint_index"),
    ("global_descriptors", "image_id"),
    ("retrieval_codes", "image_id"),
];

/// A small real bundle (the synthetic scene at its surveyed poses, `classic` features,
/// labels from the scene's label set) and a folder with one query.
fn real_bundle(dir: &Path) -> (std::path::PathBuf, std::path::PathBuf) {
    let scene = dir.join("scene");
    synthetic_scene(&scene, &["--seed", "5", "--mapping", "6", "--queries", "1", "--no-depth-preview"]);
    let bundle = dir.join("map.db");
    let o = run(
        "mapper",
        &[
            "build", "--images", s(&scene.join("mapping")), "--out", s(&bundle), "--features", "classic", "--max-keypoints", "800",
            "--intrinsics", s(&scene.join("intrinsics.txt")), "--poses", s(&scene.join("mapping_poses.txt")), "--quiet",
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    (bundle, scene.join("queries"))
}

/// A random row of `table` (its rowid), if it has one.
fn random_row(db: &Connection, table: &str, condition: &str, rng: &mut ChaCha8Rng) -> Option<i64> {
    let rows: Vec<i64> = db.prepare(&format!("SELECT rowid FROM {table} WHERE {condition}")).unwrap().query_map([], |r| r.get(0)).unwrap().map(Result::unwrap).collect();
    (!rows.is_empty()).then(|| rows[rng.random_range(0..rows.len())])
}

/// Applies one mutation of `kind` to the bundle at `path`; returns what was done and the
/// word the error must contain (the table that was changed).
fn mutate(path: &Path, kind: usize, rng: &mut ChaCha8Rng) -> Option<(String, String)> {
    let db = Connection::open(path).unwrap();
    // Damage does not ask the schema's permission.
    db.execute_batch("PRAGMA foreign_keys = OFF;").unwrap();
    match kind {
        0 => {
            let table = TABLES[rng.random_range(0..TABLES.len())];
            let row = random_row(&db, table, "1", rng)?;
            db.execute(&format!("DELETE FROM {table} WHERE rowid = {row}"), []).unwrap();
            Some((format!("deleted row {row} of {table}"), format!("table {table}")))
        }
        1 => {
            let (table, column) = BLOB_COLUMNS[rng.random_range(0..BLOB_COLUMNS.len())];
            let row = random_row(&db, table, &format!("length({column}) > 0"), rng)?;
            let len: i64 = db.query_row(&format!("SELECT length({column}) FROM {table} WHERE rowid = {row}"), [], |r| r.get(0)).unwrap();
            let cut = rng.random_range(1..=len);
            db.execute(&format!("UPDATE {table} SET {column} = substr({column}, 1, {}) WHERE rowid = {row}", len - cut), []).unwrap();
            Some((format!("cut {cut} of {len} bytes from {table}.{column} of row {row}"), format!("table {table}")))
        }
        2 => {
            let (table, column) = ID_COLUMNS[rng.random_range(0..ID_COLUMNS.len())];
            let row = random_row(&db, table, "1", rng)?;
            let max: i64 = db.query_row(&format!("SELECT max({column}) FROM {table}"), [], |r| r.get(0)).unwrap();
            let unused = max + rng.random_range(1000..1_000_000i64);
            let value = if rng.random_bool(0.2) { -7 } else { unused };
            db.execute(&format!("UPDATE {table} SET {column} = {value} WHERE rowid = {row}"), []).unwrap();
            Some((format!("set {table}.{column} of row {row} to {value}"), format!("table {table}")))
        }
        3 => {
            // A 3D point id inside a keypoints blob, pointing at no point.
            let row = random_row(&db, "keypoints", "count > 0", rng)?;
            let (count, mut ids): (i64, Vec<u8>) = db.query_row(&format!("SELECT count, point_ids FROM keypoints WHERE rowid = {row}"), [], |r| Ok((r.get(0)?, r.get(1)?))).unwrap();
            let k = rng.random_range(0..count as usize);
            ids[8 * k..8 * k + 8].copy_from_slice(&(1_000_000_000i64 + k as i64).to_le_bytes());
            db.execute("UPDATE keypoints SET point_ids = ?1 WHERE rowid = ?2", rusqlite::params![ids, row]).unwrap();
            Some((format!("point id of keypoint {k} in keypoints row {row}"), "table keypoints".into()))
        }
        _ => {
            drop(db);
            let bytes = std::fs::read(path).unwrap();
            let keep = rng.random_range(0..bytes.len());
            std::fs::write(path, &bytes[..keep]).unwrap();
            Some((format!("cut the file to {keep} of {} bytes", bytes.len()), String::new()))
        }
    }
}

fn assert_refused(o: &std::process::Output, what: &str, must_name: &[&str]) {
    let e = stderr(o);
    assert!(!o.status.success(), "{what}: accepted\n{e}");
    assert!(!e.contains("panicked"), "{what}: panic\n{e}");
    for name in must_name.iter().filter(|n| !n.is_empty()) {
        assert!(e.contains(name), "{what}: the error does not name '{name}'\n{e}");
    }
    println!("{what}: {}", e.lines().last().unwrap_or_default());
}

/// `localizer query` of the bundle at `map`: its poses, or `None` when it was refused
/// (which must name the file and `table` and leave no poses behind).
fn query_poses(map: &Path, queries: &Path, out: &Path, what: &str, table: &str) -> Option<String> {
    let _ = std::fs::remove_file(out);
    let query = run("localizer", &["query", "--map", s(map), "--images", s(queries), "--out", s(out), "--quiet"]);
    if query.status.success() {
        return Some(std::fs::read_to_string(out).unwrap());
    }
    let name = map.file_name().unwrap().to_str().unwrap();
    assert_refused(&query, &format!("query after {what}"), &[name, table]);
    assert!(!out.exists(), "query after {what} wrote poses");
    None
}

/// Every damage is refused by `mapper inspect --check`, which reads every row. Queries
/// read the catalog and the rows of the images they retrieve: each damage is refused by
/// name when a query reads it, and a query that does not read it answers exactly as
/// with the undamaged bundle. Plain `inspect` refuses by name or answers.
#[test]
fn damaged_bundles_are_refused_by_name_never_with_a_panic() {
    let dir = temp_dir("damage");
    let (bundle, queries) = real_bundle(dir.path());
    let o = run("mapper", &["inspect", "--check", s(&bundle)]);
    assert!(o.status.success(), "the undamaged bundle opens: {}", stderr(&o));
    let out = dir.path().join("poses.txt");
    let undamaged = query_poses(&bundle, &queries, &out, "nothing", "").expect("the undamaged bundle answers");
    let mut rng = ChaCha8Rng::seed_from_u64(2026);
    let (mut tried, mut refused_by_query) = (0, 0);
    for kind in 0..5 {
        for k in 0..MUTATIONS_PER_KIND {
            let copy = dir.path().join(format!("damaged_{kind}_{k}.db"));
            std::fs::copy(&bundle, &copy).unwrap();
            let Some((what, table)) = mutate(&copy, kind, &mut rng) else { continue };
            let name = copy.file_name().unwrap().to_str().unwrap().to_string();
            assert_refused(&run("mapper", &["inspect", "--check", s(&copy)]), &format!("inspect --check after {what}"), &[&name, &table]);
            let inspect = run("mapper", &["inspect", s(&copy)]);
            if !inspect.status.success() {
                assert_refused(&inspect, &format!("inspect after {what}"), &[&name, &table]);
            }
            match query_poses(&copy, &queries, &out, &what, &table) {
                Some(poses) => assert_eq!(poses, undamaged, "a query after {what} was not refused, yet answered differently"),
                None => refused_by_query += 1,
            }
            tried += 1;
        }
    }
    assert!(tried >= 4 * MUTATIONS_PER_KIND, "only {tried} mutations applied");
    // Most damage lands in rows a query of this small map reads (every image is retrieved).
    assert!(refused_by_query * 2 > tried, "queries refused only {refused_by_query} of {tried} damaged bundles");
    // Not a bundle at all.
    let noise = dir.path().join("noise.db");
    std::fs::write(&noise, (0..4096).map(|_| rng.random::<u8>()).collect::<Vec<u8>>()).unwrap();
    assert_refused(&run("mapper", &["inspect", s(&noise)]), "random bytes as a bundle", &["noise.db"]);
}

/// A map opened for queries reads an image's rows when asked: the same features and
/// points as the whole bundle holds, kept in a cache within its budget, and a row damaged
/// after the map was opened is refused, by table and row, when it is read.
#[test]
fn a_row_damaged_after_the_map_was_opened_is_refused_when_read() {
    let dir = temp_dir("late");
    let (bundle, _) = real_bundle(dir.path());
    let whole = shared::bundle::MapBundle::open(&bundle).unwrap();
    let opened = shared::bundle::MapCatalog::open(&bundle).unwrap();
    assert_eq!(opened.catalog, whole.catalog);
    assert_eq!(opened.scene_scale, whole.scene_scale());
    for (i, features) in whole.features.iter().enumerate() {
        let data = opened.features.image(i).unwrap();
        assert_eq!(&data.features, features, "image {i}");
        for (p, point) in features.iter().flat_map(|f| &f.point_ids).filter(|&&p| p >= 0).map(|&p| (p, &whole.points[p as usize])) {
            assert_eq!(data.point(p), Some(point), "point {p} of image {i}");
        }
    }
    let (images, bytes) = opened.features.cached();
    assert_eq!(images, whole.images.len(), "every image is cached within the default budget");
    // A budget of about two images keeps within it (or keeps the last image read).
    let small = shared::bundle::MapCatalog::open(&bundle).unwrap().features;
    let budget = 2 * bytes / images;
    small.set_cache_budget(budget);
    for i in 0..images {
        small.image(i).unwrap();
        let (n, held) = small.cached();
        assert!(n < images && (held <= budget || n == 1), "after image {i}: {n} images, {held} bytes for a budget of {budget}");
    }
    // A map opened and queried, then an image it has not read yet damaged through
    // another connection, then read.
    let fresh = shared::bundle::MapCatalog::open(&bundle).unwrap().features;
    fresh.image(0).unwrap();
    let last = whole.images.len() - 1;
    let db = Connection::open(&bundle).unwrap();
    db.execute("UPDATE descriptors SET data = substr(data, 1, 10) WHERE image_id = ?1", [last as i64]).unwrap();
    drop(db);
    match fresh.image(last) {
        Ok(_) => panic!("image {last} was read although its descriptors are cut short"),
        Err(e) => assert!(e.to_string().contains(&format!("table descriptors, image {last}")) && e.to_string().contains("map.db"), "{e}"),
    }
}

#[test]
fn random_bytes_as_an_image_an_intrinsics_or_a_poses_file_are_refused_by_name() {
    let dir = temp_dir("noise");
    let (bundle, queries) = real_bundle(dir.path());
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let binary: Vec<u8> = (0..3000).map(|_| rng.random::<u8>()).collect();
    let text: String = (0..3000).map(|_| if rng.random_bool(0.15) { '\n' } else { rng.random_range(' '..='~') }).collect();
    let scene = dir.path().join("scene");

    // As a query image: the other queries are done, the command fails and names it.
    let noisy_queries = dir.path().join("queries");
    std::fs::create_dir_all(&noisy_queries).unwrap();
    for e in std::fs::read_dir(&queries).unwrap() {
        let p = e.unwrap().path();
        std::fs::copy(&p, noisy_queries.join(p.file_name().unwrap())).unwrap();
    }
    std::fs::write(noisy_queries.join("noise.jpg"), &binary).unwrap();
    let out = dir.path().join("poses.txt");
    let o = run("localizer", &["query", "--map", s(&bundle), "--images", s(&noisy_queries), "--out", s(&out), "--quiet"]);
    assert_refused(&o, "random bytes as a query image", &["noise.jpg"]);
    assert!(out.exists(), "the readable query's result is written");

    for (kind, bytes) in [("binary", binary.clone()), ("text", text.into_bytes())] {
        let file = dir.path().join(format!("{kind}.txt"));
        std::fs::write(&file, &bytes).unwrap();
        let name = file.file_name().unwrap().to_str().unwrap().to_string();
        let map = dir.path().join("m.db");
        let mapping = scene.join("mapping");
        let build = |flag: &str| {
            let mut args = vec!["build", "--images", s(&mapping), "--out", s(&map), "--features", "classic", "--quiet"];
            args.extend([flag, s(&file)]);
            run("mapper", &args)
        };
        assert_refused(&build("--intrinsics"), &format!("{kind} bytes as mapper intrinsics"), &[&name]);
        assert_refused(&build("--poses"), &format!("{kind} bytes as mapper poses"), &[&name]);
        assert!(!map.exists());
        let q = run("localizer", &["query", "--map", s(&bundle), "--images", s(&queries), "--out", s(&out), "--intrinsics", s(&file), "--quiet"]);
        assert_refused(&q, &format!("{kind} bytes as localizer intrinsics"), &[&name]);
        let e = run("localizer", &["eval", "--poses", s(&file), "--gt", s(&scene.join("queries_poses.txt"))]);
        assert_refused(&e, &format!("{kind} bytes as poses to evaluate"), &[&name]);
    }
}

#[test]
fn a_cache_that_cannot_be_written_fails_the_command_not_the_query() {
    let dir = temp_dir("cachewrite");
    let (bundle, queries) = real_bundle(dir.path());
    // A cache whose features "table" is a view: reading finds nothing, storing fails.
    let cache = dir.path().join("cache.sqlite");
    let db = Connection::open(&cache).unwrap();
    db.execute_batch(
        "CREATE VIEW features AS SELECT '' AS image_sha256, '' AS fingerprint, '' AS extractor, 0 AS dim, x'' AS keypoints, x'' AS descriptors WHERE 0;",
    )
    .unwrap();
    drop(db);
    let out = dir.path().join("poses.txt");
    let o = run("localizer", &["query", "--map", s(&bundle), "--images", s(&queries), "--out", s(&out), "--cache", s(&cache), "--quiet"]);
    assert_refused(&o, "a cache that cannot be written", &["cache.sqlite"]);
    assert!(!stderr(&o).contains("not localized"), "{}", stderr(&o));
    assert!(!out.exists(), "no poses are written when the machinery fails");
}

/// A local-feature model whose outputs do not fit the decoder the manifest names (XFeat's
/// stride-8 descriptor grid read as DISK's full-resolution map, which panicked inside the
/// decoder before the outputs were checked) is refused when it loads: a named error before
/// any image is described, no cache opened, no bundle written.
#[test]
fn a_model_whose_outputs_do_not_fit_its_decoder_is_refused_before_any_image() {
    let dir = temp_dir("decoder");
    let scene = dir.path().join("scene");
    synthetic_scene(&scene, &["--seed", "5", "--mapping", "3", "--queries", "0", "--no-depth-preview"]);
    let xfeat = shared_dir().join("models-xfeat/xfeat.onnx");
    let sha = shared::model_runtime::sha256_hex(&std::fs::read(&xfeat).unwrap());
    let models = dir.path().join("models");
    std::fs::create_dir_all(&models).unwrap();
    let (bundle, cache) = (dir.path().join("map.db"), dir.path().join("cache.sqlite"));
    for (decoder, must_name) in [("disk", vec!["'feat'", "output 'descriptors'", "[1, 64, 8, 12]", "[1, 64, 64, 96]"]), ("r2d2", vec!["'feat'", "'repeatability'"]), ("aliked", vec!["'feat'", "'keypoints'"])] {
        std::fs::write(
            models.join("models.toml"),
            format!("[[model]]\nname = \"feat\"\nfile = \"{}\"\nsha256 = \"{sha}\"\ntask = \"local_features\"\nsize_multiple = 32\ndecoder = \"{decoder}\"\n", s(&xfeat)),
        )
        .unwrap();
        let o = run(
            "mapper",
            &["build", "--images", s(&scene.join("mapping")), "--out", s(&bundle), "--models", s(&models), "--features", "feat", "--cache", s(&cache), "--quiet"],
        );
        assert_refused(&o, &format!("XFeat's outputs read by the {decoder} decoder"), &must_name);
        assert!(!bundle.exists() && !cache.exists(), "nothing is written before the model is refused");
    }
}
