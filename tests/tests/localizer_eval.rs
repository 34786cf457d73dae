//! `localizer eval`: recall at thresholds, medians, missing queries, bad input.

mod common;
use common::*;

#[test]
fn eval_reports_recall_medians_and_missing_queries() {
    let dir = temp_dir("eval");
    let gt = dir.path().join("gt.txt");
    let est = dir.path().join("est.txt");
    // Camera centre = -R^T t; identity rotation, so centre = -t.
    std::fs::write(&gt, "q1.png 1 0 0 0 0 0 0\nq2.png 1 0 0 0 1 0 0\nq3.png 1 0 0 0 0 0 5\nq4.png 1 0 0 0 0 0 0\n").unwrap();
    // q1 exact, q2 0.3 m off, q3 1 m off and rotated 12 deg about z, q4 missing.
    std::fs::write(&est, "q1.png 1 0 0 0 0 0 0\nq2.png 1 0 0 0 1.3 0 0\nq3.png 0.994521895 0 0 0.104528463 0 0 6\n").unwrap();
    let o = run("localizer", &["eval", "--poses", s(&est), "--gt", s(&gt), "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let fr: Vec<f64> = v["recall"].as_array().unwrap().iter().map(|r| r["fraction"].as_f64().unwrap()).collect();
    assert_eq!(fr, vec![0.25, 0.5, 0.5]);
    assert_eq!(v["missing"], 1);
    assert_eq!(v["total"], 4);
    assert!((v["median_position_error_m"].as_f64().unwrap() - 0.3).abs() < 1e-6, "{v}");
    let text = run("localizer", &["eval", "--poses", s(&est), "--gt", s(&gt), "--thresholds", "1,20"]);
    assert!(stdout(&text).contains("(1.00 m, 20.0 deg): 75.0%"), "{}", stdout(&text));
    let bad = run("localizer", &["eval", "--poses", s(&est), "--gt", s(&gt), "--thresholds", "1;2"]);
    assert!(!bad.status.success() && stderr(&bad).contains("--thresholds"));
    let missing = run("localizer", &["eval", "--poses", s(&dir.path().join("nope.txt")), "--gt", s(&gt)]);
    assert!(!missing.status.success() && stderr(&missing).contains("nope.txt"));
}

#[test]
fn a_closed_pipe_ends_eval_quietly() {
    let dir = temp_dir("pipe");
    let gt = dir.path().join("gt.txt");
    std::fs::write(&gt, "q1.png 1 0 0 0 0 0 0\n").unwrap();
    // 5,000 threshold lines: far more than a pipe holds, so writing goes on after `head` is gone.
    let thresholds: Vec<String> = (1..=5000).map(|k| format!("{k},{k}")).collect();
    let script = format!("'{}' eval --poses '{}' --gt '{}' --thresholds '{}' | head -n 1 >/dev/null; exit ${{PIPESTATUS[0]}}", s(&binary("localizer")), s(&gt), s(&gt), thresholds.join(";"));
    let o = std::process::Command::new("bash").arg("-c").arg(script).output().unwrap();
    assert!(o.status.success(), "exit {:?}: {}", o.status, stderr(&o));
    assert!(stderr(&o).is_empty(), "{}", stderr(&o));
}
