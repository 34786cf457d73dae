//! `localizer serve` started for a test.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::time::Duration;
use std::path::Path;
use std::process::{Child, Command, Stdio};

use super::{binary, run, s, stderr, synthetic_scene, xfeat_models};

/// The synthetic street (seed 7, `queries` query photos) in `dir/scene` and its map in
/// the fast profile at the true poses, `dir/map.db`, as a field crew's service serves it.
pub fn fast_street_map(dir: &Path, queries: &str) -> (std::path::PathBuf, std::path::PathBuf) {
    let scene = dir.join("scene");
    synthetic_scene(&scene, &["--seed", "7", "--no-depth-preview", "--queries", queries]);
    let map = dir.join("map.db");
    let o = run("mapper", &["build", "--images", s(&scene.join("mapping")), "--out", s(&map), "--models", s(&xfeat_models()), "--profile", "fast", "--intrinsics", s(&scene.join("intrinsics.txt")), "--poses", s(&scene.join("mapping_poses.txt")), "--quiet"]);
    assert!(o.status.success(), "{}", stderr(&o));
    (scene, map)
}

/// One HTTP/1.1 request on a fresh connection, the image named by `X-Image-Name` when
/// `name` is given: (status, body).
pub fn request(address: &str, method: &str, path: &str, content_type: Option<&str>, name: Option<&str>, body: &[u8]) -> (u16, String) {
    let mut head = format!("{method} {path} HTTP/1.1\r\nHost: {address}\r\nConnection: close\r\nContent-Length: {}\r\n", body.len());
    if let Some(t) = content_type {
        head += &format!("Content-Type: {t}\r\n");
    }
    if let Some(n) = name {
        head += &format!("X-Image-Name: {n}\r\n");
    }
    head += "\r\n";
    let mut stream = TcpStream::connect(address).expect("connect");
    stream.set_read_timeout(Some(Duration::from_secs(300))).unwrap();
    stream.write_all(head.as_bytes()).unwrap();
    stream.write_all(body).unwrap();
    let mut response = Vec::new();
    stream.read_to_end(&mut response).unwrap();
    let text = String::from_utf8_lossy(&response).into_owned();
    let status = text.split_whitespace().nth(1).and_then(|s| s.parse().ok()).unwrap_or(0);
    (status, text.split_once("\r\n\r\n").map(|(_, b)| b.to_string()).unwrap_or_default())
}


/// `localizer serve` on a free port of the loopback, stopped when dropped.
pub struct Server {
    pub child: Child,
    /// `host:port`.
    pub address: String,
}

impl Server {
    /// The server in the fast profile (XFeat, as a field crew's service runs), with the
    /// queries' `intrinsics` file if any and `queue` places.
    pub fn start(map: &Path, intrinsics: Option<&Path>, queue: &str) -> Server {
        let models = xfeat_models();
        let mut args = vec!["serve", "--map", s(map), "--models", s(&models), "--profile", "fast", "--listen", "127.0.0.1:0", "--queue", queue];
        if let Some(file) = intrinsics {
            args.extend(["--intrinsics", s(file)]);
        }
        let mut child = Command::new(binary("localizer"))
            .args(args)
            .stderr(Stdio::piped())
            .spawn()
            .expect("start the server");
        let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
        let address = loop {
            let line = lines.next().expect("the server printed its address").unwrap();
            if let Some(rest) = line.strip_prefix("listening on http://") {
                break rest.split_whitespace().next().unwrap().to_string();
            }
        };
        // Keep reading the log so that the server never blocks on a full pipe.
        std::thread::spawn(move || for _ in lines.map_while(Result::ok) {});
        Server { child, address }
    }
}

impl Drop for Server {
    /// SIGTERM, as an operator stops it (it then removes its query folder), and SIGKILL
    /// if it has not stopped within 10 s.
    fn drop(&mut self) {
        let _ = std::process::Command::new("kill").args(["-TERM", &self.child.id().to_string()]).status();
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(10);
        while std::time::Instant::now() < deadline {
            if let Ok(Some(_)) = self.child.try_wait() {
                return;
            }
            std::thread::sleep(std::time::Duration::from_millis(50));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

