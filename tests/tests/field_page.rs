//! The field page of `localizer serve` in a real browser: Debian's headless Chromium,
//! driven by tests/browser/field_page.mjs (playwright-core; `scripts/setup_browser.sh`
//! installs both), against the real server on the synthetic street's map in the fast
//! profile. A phone-sized and a desktop-sized page upload the same query photo through
//! the form at once, with its camera line typed in; then the desktop page uploads a file
//! that is not an image. Checked: the plan drew the map's points and cameras; each page
//! says localized and shows the pose `localizer query` gives for the same photo and
//! camera; the marker stands where the true camera is, on the plan and on the screen;
//! the matches picture loaded; one page showed its place in the queue; the bad file got
//! a readable message; no script error. The map is georeferenced (`mapper align
//! --geodetic-origin`, the street's metres as east-north-up at a point in Paris), so the
//! page offers the phone's location: the phone's browser gives the true camera's position
//! with a 20 m accuracy, and its answer says it searched the map photos within 60 m of it;
//! the desktop, with no location, searched the whole map. The screenshots go to FIELD_PAGE_SHOTS when set
//! (scripts/benchmark.sh puts them in the benchmark report), else to a temporary folder.

mod common;
use common::server::{fast_street_map, request, Server};
use common::*;

use std::process::Command;

use shared::geometry::{read_poses, Pose};

/// Where the plan point `(x, y)` is drawn on the screen: the SVG's box with the square
/// `viewBox` fitted in it, centred (SVG's default `xMidYMid meet`), y flipped.
fn screen_position(x: f64, y: f64, view_box: &[f64], plan_box: &serde_json::Value) -> (f64, f64) {
    let (bx, by, bw, bh) = (plan_box["x"].as_f64().unwrap(), plan_box["y"].as_f64().unwrap(), plan_box["width"].as_f64().unwrap(), plan_box["height"].as_f64().unwrap());
    // The plan's 1 px border.
    let (bx, by, bw, bh) = (bx + 1.0, by + 1.0, bw - 2.0, bh - 2.0);
    let scale = (bw / view_box[2]).min(bh / view_box[3]);
    let (ox, oy) = (bx + (bw - view_box[2] * scale) / 2.0, by + (bh - view_box[3] * scale) / 2.0);
    (ox + (x - view_box[0]) * scale, oy + (-y - view_box[1]) * scale)
}

fn numbers(line: &str) -> Vec<f64> {
    line.split_whitespace().skip(1).map(|v| v.parse().unwrap_or(f64::NAN)).collect()
}

#[test]
fn a_photo_uploaded_through_the_page_lands_where_localizer_query_puts_it() {
    let browser = std::env::var("CHROMIUM").unwrap_or_else(|_| "/usr/bin/chromium".into());
    let driver = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("browser");
    assert!(std::path::Path::new(&browser).is_file() && driver.join("node_modules/playwright-core").is_dir(), "the browser test needs Chromium ({browser}) and tests/browser/node_modules: run scripts/setup_browser.sh");

    let dir = temp_dir("field-page");
    let (scene, built) = fast_street_map(dir.path(), "1");
    let origin: shared::georeference::GeodeticPoint = "48.8867,2.3431,130".parse().unwrap();
    let map = dir.path().join("map_georeferenced.db");
    let o = run("mapper", &["align", s(&built), "--poses", s(&scene.join("mapping_poses.txt")), "--geodetic-origin", &origin.to_string(), "--out", s(&map)]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("it is georeferenced"), "{}", stdout(&o));
    let photo = scene.join("queries/query_000.png");
    let intrinsics = scene.join("queries_intrinsics.txt");
    let reference = dir.path().join("reference.txt");
    let o = run("localizer", &["query", "--map", s(&map), "--models", s(&xfeat_models()), "--profile", "fast", "--images", s(&photo), "--intrinsics", s(&intrinsics), "--out", s(&reference), "--quiet"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let reference = read_poses(&reference).unwrap()["query_000.png"];
    let truth: Pose = read_poses(&scene.join("queries_poses.txt")).unwrap()["query_000.png"];
    let camera_line = std::fs::read_to_string(&intrinsics).unwrap().lines().find_map(|l| l.strip_prefix("query_000.png ").map(str::to_string)).expect("the query's camera");
    let bad_file = dir.path().join("site_notes.jpg");
    std::fs::write(&bad_file, "not a photo: notes typed on the phone\n").unwrap();
    let shots = std::env::var_os("FIELD_PAGE_SHOTS").map(std::path::PathBuf::from).unwrap_or_else(|| dir.path().join("shots"));
    std::fs::create_dir_all(&shots).unwrap();

    // The camera comes from the page's form only.
    let server = Server::start(&map, None, "4");
    let (status, overview) = request(&server.address, "GET", "/map/overview", None, None, b"");
    assert_eq!(status, 200, "{overview}");
    let overview: serde_json::Value = serde_json::from_str(&overview).unwrap();
    // The street is in surveyed metres, z up: the plan is its ground.
    assert_eq!(overview["up_source"], "survey_z");
    assert_eq!(overview["up"], serde_json::json!([0.0, 0.0, 1.0]));
    let axis = |k: &str| -> nalgebra::Vector3<f64> { nalgebra::Vector3::from_iterator(overview[k].as_array().unwrap().iter().map(|v| v.as_f64().unwrap())) };
    let (right, forward) = (axis("right"), axis("forward"));
    let centre = truth.center();
    let (truth_x, truth_y) = (centre.dot(&right), centre.dot(&forward));
    let at = shared::georeference::GeodeticPoint::from_enu(centre.into(), &origin);
    let geolocation = format!("{},{},20", at.latitude_deg, at.longitude_deg);

    let run_driver = Command::new("node")
        .current_dir(&driver)
        .env("CHROMIUM", &browser)
        .args(["field_page.mjs", &format!("http://{}/", server.address), s(&photo), &camera_line, s(&bad_file), s(&shots), &geolocation])
        .output()
        .expect("run node (scripts/setup_browser.sh)");
    assert!(run_driver.status.success(), "the browser driver failed:\n{}\n{}", stderr(&run_driver), stdout(&run_driver));
    let seen: serde_json::Value = serde_json::from_slice(&run_driver.stdout).expect("the driver prints JSON");
    drop(server);

    let mut waited = false;
    for name in ["phone", "desktop"] {
        let page = &seen["pages"][name];
        assert_eq!(page["errors"].as_array().map(Vec::len), Some(0), "{name}: script or load errors: {}", page["errors"]);
        assert!(page["plan_points"].as_u64().unwrap() >= 3 && page["plan_cameras"].as_u64().unwrap() == overview["cameras"].as_array().unwrap().len() as u64, "{name}: the plan lacks the map: {page}");
        assert_eq!((page["verdict_state"].as_str(), page["verdict_status"].as_u64()), (Some("localized"), Some(200)), "{name}: {}", page["verdict_text"]);
        let verdict = page["verdict_text"].as_str().unwrap();
        assert!(verdict.contains("inliers"), "{name}: {verdict}");
        assert_eq!(page["location_offered"], true, "{name}: a georeferenced map, but the page does not offer the location");
        // 20 m of accuracy: a 60 m region, which holds the whole street, so the pose is
        // the one found without it.
        let cameras = overview["cameras"].as_array().unwrap().len();
        let searched = format!("Searched the {cameras} map photos within 60 m of the phone's location.");
        assert_eq!(verdict.contains(&searched), name == "phone", "{name}: {verdict}");
        // The same pose as `localizer query` (the file's 12 decimals).
        let shown = numbers(page["pose_line"].as_str().unwrap());
        let expected: Vec<f64> = reference.qvec().into_iter().chain(reference.tvec()).collect();
        assert_eq!(shown.len(), 7, "{name}: pose line {}", page["pose_line"]);
        for (a, b) in shown.iter().zip(&expected) {
            assert!((a - b).abs() <= 1e-9, "{name}: the page shows {a}, localizer query {b}");
        }
        // The marker: at the pose's place on the plan, which is the true camera's within
        // the pose's own error, and drawn there on the screen.
        let estimate = &page["estimate"];
        let (x, y) = (estimate["x"].as_f64().unwrap(), estimate["y"].as_f64().unwrap());
        let error = reference.position_error(&truth);
        assert!(((x - truth_x).powi(2) + (y - truth_y).powi(2)).sqrt() <= error + 1e-9, "{name}: marker at ({x}, {y}), the truth at ({truth_x}, {truth_y}), pose error {error} m");
        let view_box: Vec<f64> = page["view_box"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
        let (sx, sy) = screen_position(x, y, &view_box, &page["plan_box"]);
        let circle = &estimate["screen"];
        let (cx, cy) = (circle["x"].as_f64().unwrap() + circle["width"].as_f64().unwrap() / 2.0, circle["y"].as_f64().unwrap() + circle["height"].as_f64().unwrap() / 2.0);
        assert!((cx - sx).abs() <= 1.5 && (cy - sy).abs() <= 1.5, "{name}: marker drawn at ({cx}, {cy}), expected ({sx}, {sy})");
        assert!(page["matches_width"].as_u64().unwrap() > 0 && page["matches_alt"].as_str().unwrap().contains("map image map_"), "{name}: matches picture {} / {}", page["matches_width"], page["matches_alt"]);
        let history = page["history"].as_array().unwrap();
        assert!(history.len() == 1 && history[0].as_str().unwrap().contains("query_000.png") && history[0].as_str().unwrap().contains("localized"), "{name}: session list {history:?}");
        let statuses: Vec<&str> = page["status_texts"].as_array().unwrap().iter().filter_map(|t| t.as_str()).collect();
        assert!(statuses.iter().any(|t| t.starts_with("Localizing")), "{name}: no progress shown: {statuses:?}");
        waited |= statuses.iter().any(|t| t.starts_with("Waiting: 1 photo ahead"));
        assert_eq!(page["horizontal_overflow"], false, "{name}: the page is wider than the screen");
        assert!(page["button_enabled"].as_bool().unwrap(), "{name}: the button stays disabled");
        let shot = image::open(page["screenshot"].as_str().unwrap()).expect("a screenshot");
        assert!(shot.width() >= 390, "{name}: screenshot {}x{}", shot.width(), shot.height());
    }
    assert!(waited, "neither page showed its place in the queue, though both were sent at once");

    let bad = &seen["bad_file"];
    assert_eq!((bad["verdict_state"].as_str(), bad["verdict_status"].as_u64()), (Some("refused"), Some(400)), "{bad}");
    assert!(bad["verdict_text"].as_str().unwrap().contains("cannot read the image") && bad["estimate"].is_null(), "{}", bad["verdict_text"]);
    eprintln!("field page: screenshots in {}", shots.display());
}
