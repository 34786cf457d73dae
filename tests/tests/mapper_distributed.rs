//! Mapping spread over a Ray cluster (scripts/ray_map.py) on a local cluster: a head and
//! one more worker node, each of one CPU, as processes of this machine. The describe and
//! match stages run as Ray tasks on both nodes, then the build. It must give the same
//! network outputs, matches and bundle as one `mapper build`.

mod common;
use common::*;

use std::os::unix::process::CommandExt;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").and_then(|l| l.local_addr()).map(|a| a.port()).expect("a free port")
}

/// A Ray cluster of this machine's processes, stopped (each node's process group killed)
/// when dropped.
struct LocalCluster {
    address: String,
    env: Vec<(String, String)>,
    nodes: Vec<Child>,
}

impl LocalCluster {
    /// A head and `workers` more nodes, each with one CPU, their files under `dir`.
    fn start(dir: &Path, workers: usize) -> LocalCluster {
        let token = dir.join("auth_token");
        std::fs::write(&token, format!("{:032x}{:032x}", rand::random::<u128>(), rand::random::<u128>())).unwrap();
        let env = vec![("RAY_AUTH_TOKEN_PATH".to_string(), s(&token).to_string()), ("RAY_USAGE_STATS_ENABLED".to_string(), "0".to_string())];
        let port = free_port();
        let address = format!("127.0.0.1:{port}");
        let temp = dir.join("ray");
        let mut cluster = LocalCluster { address: address.clone(), env, nodes: Vec::new() };
        let common = ["--block", "--num-cpus", "1", "--disable-usage-stats", "--temp-dir", s(&temp)];
        let port = port.to_string();
        let mut head = vec!["--head", "--port", port.as_str(), "--include-dashboard=false"];
        head.extend_from_slice(&common);
        cluster.start_node(&dir.join("head.log"), &head);
        for w in 0..workers {
            let mut worker = vec!["--address", address.as_str()];
            worker.extend_from_slice(&common);
            cluster.start_node(&dir.join(format!("worker_{w}.log")), &worker);
        }
        cluster
    }

    /// `ray start` of one node, waited for until it says that it runs.
    fn start_node(&mut self, log: &Path, args: &[&str]) {
        let out = std::fs::File::create(log).unwrap();
        let child = Command::new(project_root().join(".venv/bin/ray"))
            .arg("start")
            .args(args)
            .envs(self.env.iter().cloned())
            .stdout(out.try_clone().unwrap())
            .stderr(out)
            .stdin(Stdio::null())
            .process_group(0)
            .spawn()
            .expect("ray start (run scripts/setup.sh: it installs ray into .venv)");
        self.nodes.push(child);
        let started = Instant::now();
        loop {
            let text = std::fs::read_to_string(log).unwrap_or_default();
            if text.contains("Ray runtime started") {
                return;
            }
            let exited = self.nodes.last_mut().unwrap().try_wait().unwrap();
            assert!(exited.is_none() && started.elapsed() < Duration::from_secs(180), "a Ray node did not start:\n{text}");
            std::thread::sleep(Duration::from_millis(200));
        }
    }
}

impl Drop for LocalCluster {
    fn drop(&mut self) {
        // Each node's whole process group, at once: `ray start --block` takes more than
        // 20 s to act on SIGTERM or SIGINT, and the cluster holds nothing to save.
        for child in self.nodes.iter_mut().rev() {
            let _ = Command::new("kill").args(["-s", "KILL", "--", &format!("-{}", child.id())]).status();
            let _ = child.wait();
        }
    }
}

/// Every row of every table of an SQLite file, as text, sorted per table; `keep` may
/// drop or rewrite a row (table, row) before it is compared.
fn tables(path: &Path, keep: impl Fn(&str, Vec<String>) -> Option<Vec<String>>) -> std::collections::BTreeMap<String, Vec<Vec<String>>> {
    let db = rusqlite::Connection::open_with_flags(path, rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY).unwrap();
    let names: Vec<String> = db.prepare("SELECT name FROM sqlite_master WHERE type = 'table' ORDER BY name").unwrap().query_map([], |r| r.get(0)).unwrap().map(Result::unwrap).collect();
    let mut out = std::collections::BTreeMap::new();
    for name in names {
        let mut statement = db.prepare(&format!("SELECT * FROM {name}")).unwrap();
        let columns = statement.column_count();
        let mut rows: Vec<Vec<String>> = statement
            .query_map([], |r| Ok((0..columns).map(|c| format!("{:?}", r.get::<_, rusqlite::types::Value>(c).unwrap())).collect::<Vec<_>>()))
            .unwrap()
            .map(Result::unwrap)
            .filter_map(|row| keep(&name, row))
            .collect();
        rows.sort();
        out.insert(name, rows);
    }
    out
}

/// A bundle's rows without the dates it was written on (`created_at`, each lineage step's date).
fn bundle_tables(path: &Path) -> std::collections::BTreeMap<String, Vec<Vec<String>>> {
    tables(path, |table, row| match (table, row.first().map(String::as_str)) {
        ("metadata", Some(r#"Text("created_at")"#)) => None,
        ("metadata", Some(r#"Text("lineage")"#)) => {
            let text = row[1].strip_prefix("Text(").and_then(|t| t.strip_suffix(')')).expect("lineage is text");
            let mut lineage: serde_json::Value = serde_json::from_str(&serde_json::from_str::<String>(text).unwrap()).unwrap();
            for step in lineage.as_array_mut().unwrap() {
                step.as_object_mut().unwrap().remove("date");
            }
            Some(vec![row[0].clone(), lineage.to_string()])
        }
        _ => Some(row),
    })
}

#[test]
fn a_build_spread_over_a_local_ray_cluster_gives_the_single_process_bundle() {
    let dir = temp_dir("ray");
    let scene = dir.path().join("scene");
    synthetic_scene(&scene, &["--seed", "3", "--mapping", "8", "--queries", "1", "--no-depth-preview"]);
    let images = scene.join("mapping");
    let models = xfeat_models();
    let (intrinsics, poses) = (scene.join("intrinsics.txt"), scene.join("mapping_poses.txt"));
    let build_options = ["--models", s(&models), "--profile", "fast", "--intrinsics", s(&intrinsics), "--poses", s(&poses), "--quiet"];

    let single = dir.path().join("single.db");
    let single_cache = dir.path().join("single_cache.sqlite");
    let mut args = vec!["build", "--images", s(&images), "--out", s(&single), "--cache", s(&single_cache)];
    args.extend_from_slice(&build_options);
    let o = run("mapper", &args);
    assert!(o.status.success(), "{}", stderr(&o));

    let cluster = LocalCluster::start(dir.path(), 1);
    let (distributed, work) = (dir.path().join("distributed.db"), dir.path().join("work"));
    let driver = Command::new(project_python())
        .arg(project_root().join("scripts/ray_map.py"))
        .args(["--images", s(&images), "--out", s(&distributed), "--work", s(&work), "--address", &cluster.address, "--tasks", "2", "--mapper", s(&binary("mapper")), "--"])
        .args(build_options)
        .envs(cluster.env.iter().cloned())
        .output()
        .unwrap();
    assert!(driver.status.success(), "the driver failed: {}", stderr(&driver));
    assert!(!stderr(&driver).contains("warning:"), "{}", stderr(&driver));
    drop(cluster);

    // Both nodes ran a task of each stage: each has one CPU and each task takes one.
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(work.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["nodes"], 2, "{report}");
    for stage in ["describe", "match"] {
        let nodes: std::collections::BTreeSet<&str> = report["stages"][stage]["tasks"].as_array().unwrap().iter().map(|t| t["node"].as_str().unwrap()).collect();
        assert_eq!(nodes.len(), 2, "the {stage} tasks ran on {nodes:?}");
    }
    // The build found every network output and every pair's matches in the merged cache.
    let from_cache = &report["build"]["from_cache"];
    assert_eq!((from_cache["feature_sets_from_cache"].as_u64(), from_cache["pairs_from_cache"].as_u64()), (Some(8), Some(28)), "{from_cache}");

    // The same features, labels, depth maps, global outputs and matches as one process computed ...
    let keep_all = |_: &str, row: Vec<String>| Some(row);
    let (one, merged) = (tables(&single_cache, keep_all), tables(&work.join("network_outputs.sqlite"), keep_all));
    for table in ["features", "labels", "outputs", "matches"] {
        assert!(!one[table].is_empty(), "the single-process cache has no {table}");
        assert!(one[table] == merged[table], "the {table} of the distributed build differ ({} rows against {})", merged[table].len(), one[table].len());
    }
    // ... and the same bundle, row for row, but for the dates it was written on.
    let (a, b) = (bundle_tables(&single), bundle_tables(&distributed));
    assert!(!a["points3d"].is_empty() && !a["observations"].is_empty());
    for (table, rows) in &a {
        assert!(rows == &b[table], "table {table} of the bundles differs");
    }
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
}
