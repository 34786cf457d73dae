//! `localizer serve` under load and bad input, on a real socket with the synthetic
//! scene's map and the toolkit's networks in the fast profile (XFeat, as a field crew's
//! service runs; `../shared/models-xfeat`): 4 concurrent clients send 200 requests, good
//! queries mixed with empty bodies, single bytes, random bytes, a truncated JPEG, a PNG
//! header announcing 30,000 x 30,000 pixels, a 1x1 image, a wrong content type and a
//! camera line with the wrong parameter count. Every good query must get the pose
//! `localizer query` gives for the same file (within 1e-9), every bad input a 4xx with a
//! message naming the problem, the server must stay up and its resident memory must not
//! grow; a full queue must be answered 503 at once. Prints the latency percentiles, the
//! status histogram and the resident memory.

mod common;
use common::server::{fast_street_map, request, Server};
use common::*;

use std::collections::BTreeMap;
use std::time::Instant;

use shared::geometry::read_poses;

fn multipart(image: &[u8], camera: &str) -> (String, Vec<u8>) {
    multipart_fields(image, &[("camera", camera)])
}

/// A multipart body of the field `image` and the text fields given.
fn multipart_fields(image: &[u8], fields: &[(&str, &str)]) -> (String, Vec<u8>) {
    let boundary = "semlocboundary7f3a";
    let mut body = Vec::new();
    body.extend_from_slice(format!("--{boundary}\r\nContent-Disposition: form-data; name=\"image\"; filename=\"query.png\"\r\nContent-Type: image/png\r\n\r\n").as_bytes());
    body.extend_from_slice(image);
    for (name, value) in fields {
        body.extend_from_slice(format!("\r\n--{boundary}\r\nContent-Disposition: form-data; name=\"{name}\"\r\n\r\n{value}").as_bytes());
    }
    body.extend_from_slice(format!("\r\n--{boundary}--\r\n").as_bytes());
    (format!("multipart/form-data; boundary={boundary}"), body)
}

/// A PNG whose header announces `width` x `height` pixels, with a tiny IDAT.
fn png_header_only(width: u32, height: u32) -> Vec<u8> {
    let chunk = |kind: &[u8], data: &[u8]| {
        let mut c = (data.len() as u32).to_be_bytes().to_vec();
        c.extend_from_slice(kind);
        c.extend_from_slice(data);
        let mut h = crc32fast::Hasher::new();
        h.update(kind);
        h.update(data);
        c.extend_from_slice(&h.finalize().to_be_bytes());
        c
    };
    let mut ihdr = width.to_be_bytes().to_vec();
    ihdr.extend_from_slice(&height.to_be_bytes());
    ihdr.extend_from_slice(&[8, 2, 0, 0, 0]);
    let mut png = b"\x89PNG\r\n\x1a\n".to_vec();
    png.extend(chunk(b"IHDR", &ihdr));
    png.extend(chunk(b"IDAT", &[0x78, 0x9c, 0x03, 0x00, 0x00, 0x00, 0x00, 0x01]));
    png.extend(chunk(b"IEND", &[]));
    png
}

fn resident_kib(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    status.lines().find(|l| l.starts_with("VmRSS:")).and_then(|l| l.split_whitespace().nth(1)).and_then(|v| v.parse().ok()).unwrap_or(0)
}

#[test]
fn the_server_answers_as_localizer_query_under_load_and_bad_input() {
    let dir = temp_dir("serve");
    let (scene, map) = fast_street_map(dir.path(), "4");
    let intrinsics = scene.join("queries_intrinsics.txt");
    let reference = dir.path().join("reference.txt");
    let report = dir.path().join("reference.json");
    let o = run("localizer", &["query", "--map", s(&map), "--models", s(&xfeat_models()), "--profile", "fast", "--images", s(&scene.join("queries")), "--intrinsics", s(&intrinsics), "--out", s(&reference), "--report", s(&report), "--quiet"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let reference = read_poses(&reference).unwrap();
    let reports: serde_json::Value = serde_json::from_slice(&std::fs::read(&report).unwrap()).unwrap();
    let mut compute: Vec<f64> = reports.as_array().unwrap().iter().filter_map(|r| r["timings_ms"]["total"].as_f64()).collect();
    compute.sort_by(f64::total_cmp);

    let queries: Vec<(String, Vec<u8>)> = {
        let mut names: Vec<String> = reference.keys().cloned().collect();
        names.sort();
        names.iter().map(|n| (n.clone(), std::fs::read(scene.join("queries").join(n)).unwrap())).collect()
    };
    assert!(!queries.is_empty(), "localizer query localized the queries");
    let first = image::load_from_memory(&queries[0].1).unwrap();
    let mut jpeg = Vec::new();
    first.write_to(&mut std::io::Cursor::new(&mut jpeg), image::ImageFormat::Jpeg).unwrap();
    let truncated = jpeg[..jpeg.len() / 3].to_vec();
    let mut one_pixel = Vec::new();
    image::RgbImage::new(1, 1).write_to(&mut std::io::Cursor::new(&mut one_pixel), image::ImageFormat::Png).unwrap();
    let random: Vec<u8> = (0..4096u32).map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8).collect();
    let (multipart_type, bad_camera) = multipart(&queries[0].1, "PINHOLE 640 480 576 576 320");
    let (_, bad_prior) = multipart_fields(&queries[0].1, &[("near", "1,2")]);
    let (_, bad_geolocation) = multipart_fields(&queries[0].1, &[("geolocation", "48.8867,2.3431")]);
    // (kind, content type, body, the words the message must contain)
    let bad: Vec<(&str, &str, Vec<u8>, &str)> = vec![
        ("empty body", "image/png", Vec::new(), "empty body"),
        ("one byte", "image/png", vec![0x42], "not a JPEG, PNG or TIFF"),
        ("random bytes", "application/octet-stream", random, "not a JPEG, PNG or TIFF"),
        ("truncated JPEG", "image/jpeg", truncated, "truncated"),
        ("decompression bomb", "image/png", png_header_only(30_000, 30_000), "30000 x 30000"),
        ("1x1 image", "image/png", one_pixel, "1x1"),
        ("wrong content type", "text/plain", queries[0].1.clone(), "content type text/plain"),
        ("camera with 3 of 4 parameters", &multipart_type, bad_camera, "PINHOLE takes 4 parameters"),
        ("position prior of 2 values", &multipart_type, bad_prior, "X,Y,R or X,Y,Z,R"),
        ("geolocation without its accuracy", &multipart_type, bad_geolocation, "LAT,LON,ACCURACY"),
    ];

    let server = Server::start(&map, Some(&intrinsics), "8");
    let pid = server.child.id();
    let address = server.address.clone();

    // Sequential good queries first: the latency of one request, with nothing queued.
    let mut sequential = Vec::new();
    for (name, bytes) in &queries {
        let t = Instant::now();
        let (status, body) = request(&address, "POST", "/localize", Some("image/png"), Some(name), bytes);
        sequential.push(t.elapsed().as_secs_f64() * 1e3);
        assert_eq!(status, 200, "{name}: {body}");
    }
    sequential.sort_by(f64::total_cmp);

    // 200 requests from 4 clients: every tenth a good query, the others bad input in turn.
    let total = 200;
    let plan: Vec<usize> = (0..total).collect();
    let rss_after_10 = std::sync::Mutex::new(0u64);
    let done = std::sync::atomic::AtomicUsize::new(0);
    let results: Vec<(usize, u16, String, f64)> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..4)
            .map(|client| {
                let (plan, queries, bad, address, done, rss_after_10) = (&plan, &queries, &bad, &address, &done, &rss_after_10);
                scope.spawn(move || {
                    let mut out = Vec::new();
                    for &i in plan.iter().skip(client).step_by(4) {
                        let t = Instant::now();
                        let (status, body) = if i % 10 == 0 {
                            let (name, bytes) = &queries[(i / 10) % queries.len()];
                            request(address, "POST", "/localize", Some("image/png"), Some(name), bytes)
                        } else {
                            let (_, content_type, body, _) = &bad[i % bad.len()];
                            request(address, "POST", "/localize", Some(content_type), None, body)
                        };
                        out.push((i, status, body, t.elapsed().as_secs_f64() * 1e3));
                        if done.fetch_add(1, std::sync::atomic::Ordering::SeqCst) + 1 == 10 {
                            *rss_after_10.lock().unwrap() = resident_kib(pid);
                        }
                    }
                    out
                })
            })
            .collect();
        handles.into_iter().flat_map(|h| h.join().unwrap()).collect()
    });
    let rss_end = resident_kib(pid);
    let rss_10 = *rss_after_10.lock().unwrap();

    let mut histogram: BTreeMap<u16, usize> = BTreeMap::new();
    let mut good_latency = Vec::new();
    for (i, status, body, ms) in &results {
        *histogram.entry(*status).or_default() += 1;
        let answer: serde_json::Value = serde_json::from_str(body).unwrap_or_else(|_| panic!("request {i}: not JSON: {body}"));
        if i % 10 == 0 {
            good_latency.push(*ms);
            assert_eq!(*status, 200, "request {i}: {body}");
            let name = answer["name"].as_str().unwrap();
            let expected = &reference[name];
            let q: Vec<f64> = answer["pose"]["qvec"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
            let t: Vec<f64> = answer["pose"]["tvec"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
            for (a, b) in q.iter().zip(expected.qvec()).chain(t.iter().zip(expected.tvec())) {
                assert!((a - b).abs() <= 1e-9, "{name}: served {a}, localizer query {b}");
            }
        } else {
            let (kind, _, _, words) = &bad[i % bad.len()];
            let failure = answer["failure"].as_str().unwrap_or("");
            assert!((400..500).contains(status), "{kind}: status {status}: {body}");
            assert!(failure.contains(words), "{kind}: the message '{failure}' does not name the problem ({words})");
        }
    }
    good_latency.sort_by(f64::total_cmp);
    let all: Vec<f64> = {
        let mut v: Vec<f64> = results.iter().map(|r| r.3).collect();
        v.sort_by(f64::total_cmp);
        v
    };
    let pct = |v: &[f64], q: f64| shared::evaluation::quantile(v, q).expect("latencies were measured");
    println!("status histogram: {histogram:?}");
    println!("latency of all 200 (ms): p50 {:.1}, p90 {:.1}, p99 {:.1}", pct(&all, 0.5), pct(&all, 0.9), pct(&all, 0.99));
    println!("latency of the 20 good queries under load (ms, queueing included): p50 {:.1}, p90 {:.1}", pct(&good_latency, 0.5), pct(&good_latency, 0.9));
    println!("one good query at a time (ms): p50 {:.1} over {}; localizer query's compute time per query: median {:.1}", pct(&sequential, 0.5), sequential.len(), pct(&compute, 0.5));
    println!("server resident memory: {rss_10} KiB after 10 requests, {rss_end} KiB after 200");
    assert_eq!(histogram.values().sum::<usize>(), total);

    // Still up, and it says so.
    let (status, body) = request(&address, "GET", "/health", None, None, b"");
    assert_eq!(status, 200, "{body}");
    // A small map is searched whole (retrieval codes from 10,000 images).
    let health: serde_json::Value = serde_json::from_str(&body).unwrap();
    assert_eq!(health["retrieval"], "exact", "{body}");
    let (status, metrics) = request(&address, "GET", "/metrics", None, None, b"");
    assert_eq!(status, 200, "{metrics}");
    check_metrics(&metrics, &histogram, sequential.len());
    assert!(rss_end as f64 <= 1.10 * rss_10 as f64, "resident memory grew from {rss_10} KiB to {rss_end} KiB");
    // A position prior a kilometre from every map camera: read, not localized, and why.
    let (content_type, far) = multipart_fields(&queries[0].1, &[("near", "1000,1000,5")]);
    let (status, body) = request(&address, "POST", "/localize", Some(&content_type), None, &far);
    assert!(status == 422 && body.contains("position prior"), "{status}: {body}");
    // A phone's geolocation on a map that is not placed on the Earth: localized without
    // it, and the answer says why it was not used.
    let (content_type, located) = multipart_fields(&queries[0].1, &[("geolocation", "48.8867,2.3431,10")]);
    let (status, body) = request(&address, "POST", "/localize", Some(&content_type), None, &located);
    let answer: serde_json::Value = serde_json::from_str(&body).unwrap();
    assert!(status == 200 && answer["report"]["prior"].is_null() && answer["report"]["prior_note"].as_str().is_some_and(|n| n.contains("not georeferenced")), "{status}: {body}");
    drop(server);

    // A queue of one: of four simultaneous good queries, one is localized while one
    // waits; the others find the queue full and are answered 503 at once.
    let server = Server::start(&map, Some(&intrinsics), "1");
    let statuses: Vec<(u16, f64)> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..4)
            .map(|_| {
                let (address, bytes, queries) = (&server.address, &queries[0].1, &queries);
                scope.spawn(move || {
                    let t = Instant::now();
                    let (status, _) = request(address, "POST", "/localize", Some("image/png"), Some(&queries[0].0), bytes);
                    (status, t.elapsed().as_secs_f64() * 1e3)
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    println!("queue of one, four at once: {statuses:?}");
    assert!(statuses.iter().any(|s| s.0 == 503), "{statuses:?}");
    assert!(statuses.iter().filter(|s| s.0 == 200).count() >= 1, "{statuses:?}");
    assert!(statuses.iter().all(|s| s.0 == 200 || s.0 == 503), "{statuses:?}");
}

/// `/metrics` read back with a Prometheus text-format parser, as a scraper reads it: the
/// requests by status are the ones the clients counted (`sequential` good queries before
/// the load), and the latency is a histogram a dashboard can take a p95 from: cumulative
/// buckets from 0.1 s to minutes, every request in `+Inf`, a positive sum.
fn check_metrics(text: &str, statuses: &BTreeMap<u16, usize>, sequential: usize) {
    let scrape = prometheus_parse::Scrape::parse(text.lines().map(|l| Ok(l.to_string()))).expect("/metrics parses");
    let value = |sample: &prometheus_parse::Sample| match &sample.value {
        prometheus_parse::Value::Counter(v) | prometheus_parse::Value::Gauge(v) | prometheus_parse::Value::Untyped(v) => *v,
        other => panic!("{}: not a number: {other:?}", sample.metric),
    };
    let mut expected = statuses.clone();
    *expected.entry(200).or_default() += sequential;
    for (status, n) in &expected {
        let sample = scrape
            .samples
            .iter()
            .find(|s| s.metric == "semloc_requests_total" && s.labels.get("status") == Some(&status.to_string()[..]))
            .unwrap_or_else(|| panic!("no semloc_requests_total for status {status} in\n{text}"));
        assert_eq!(value(sample) as usize, *n, "status {status}:\n{text}");
    }
    let answered: usize = expected.iter().filter(|(s, _)| **s != 202).map(|(_, n)| n).sum();
    let latency = scrape.samples.iter().find(|s| s.metric == "semloc_request_duration_seconds").unwrap_or_else(|| panic!("no latency histogram in\n{text}"));
    let prometheus_parse::Value::Histogram(buckets) = &latency.value else { panic!("the latency is not a histogram: {:?}", latency.value) };
    let bounds: Vec<f64> = buckets.iter().map(|b| b.less_than).collect();
    assert!(bounds.first() == Some(&0.1) && bounds.iter().any(|&b| b >= 120.0) && bounds.last() == Some(&f64::INFINITY), "{bounds:?}");
    assert!(buckets.windows(2).all(|w| w[0].less_than < w[1].less_than && w[0].count <= w[1].count), "{buckets:?}");
    assert_eq!(buckets.last().map(|b| b.count as usize), Some(answered), "{text}");
    let scalar = |name: &str| scrape.samples.iter().find(|s| s.metric == name).map(value).unwrap_or_else(|| panic!("no {name} in\n{text}"));
    assert_eq!(scalar("semloc_request_duration_seconds_count") as usize, answered, "{text}");
    assert!(scalar("semloc_request_duration_seconds_sum") > 0.0, "{text}");
}
