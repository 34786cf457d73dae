//! `localizer serve`: the query pipeline behind HTTP, with the bundle and the networks
//! loaded once.
//!
//! - `POST /localize`: the image as the body (`image/*` or `application/octet-stream`),
//!   or `multipart/form-data` with a field `image` and optional fields `camera`
//!   (`MODEL width height params...`, used as given) and `name`. The answer is JSON
//!   ([`Answer`]). Status codes: 200 localized; 400 unreadable image or bad camera line;
//!   413 body or decoded image too large; 415 another content type; 422 read but not
//!   localized (the reason is in the answer); 500 a failure of the machinery (a panic
//!   included: the server answers it and serves the next request); 503 the queue is full;
//!   504 the per-request time limit passed.
//! - `GET /health`: the map, its image and point counts, the models and their hashes, uptime.
//! - `GET /metrics`: requests by status, failures and latency quantiles, in the Prometheus
//!   text format.
//!
//! One localization runs at a time: the networks (ONNX Runtime) and the matcher (GEMM)
//! already use every core, so a second in parallel would only split them and make both
//! late. Requests wait in a bounded queue of `--queue` places, served in order; one that
//! finds it full is answered 503 at once rather than piling up. The size limits are
//! checked before decoding: the body's length, then the pixel count the image header
//! announces. SIGINT or SIGTERM stop accepting connections and let the requests in flight
//! finish. One log line per request goes to standard error.

use std::collections::{BTreeMap, VecDeque};
use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use axum::body::Bytes;
use axum::extract::{DefaultBodyLimit, FromRequest, Multipart, Request, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::Router;
use clap::Args;
use serde::Serialize;
use tokio::sync::{mpsc, oneshot};

use crate::query::{BadInput, Pipeline, PipelineArgs};
use shared::localization::QueryReport;

#[derive(Args, Debug)]
pub struct ServeArgs {
    #[command(flatten)]
    pipeline: PipelineArgs,
    /// Address to listen on (port 0: any free port, printed at start).
    #[arg(long, default_value = "127.0.0.1:8080")]
    listen: SocketAddr,
    /// Requests that may wait while one is localized; more are answered 503.
    #[arg(long, default_value_t = 8)]
    queue: usize,
    /// Per-request time limit in seconds, waiting included (504 after it).
    #[arg(long, default_value_t = 120.0)]
    timeout_s: f64,
    /// Largest request body, in MiB (413 above it).
    #[arg(long, default_value_t = 32)]
    max_body_mib: usize,
    /// Largest image, in decoded pixels, checked on the header before decoding (413 above it).
    #[arg(long, default_value_t = 50_000_000)]
    max_pixels: u64,
}

/// The answer to `POST /localize`.
#[derive(Serialize)]
struct Answer {
    name: String,
    localized: bool,
    /// Why not, when not localized (or the request was refused).
    #[serde(skip_serializing_if = "Option::is_none")]
    failure: Option<String>,
    /// World-to-camera rotation (qw, qx, qy, qz) and translation, and the camera centre.
    #[serde(skip_serializing_if = "Option::is_none")]
    pose: Option<PoseAnswer>,
    #[serde(skip_serializing_if = "Option::is_none")]
    inliers: Option<usize>,
    #[serde(skip_serializing_if = "Option::is_none")]
    mean_reprojection_error_px: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    focal_px: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    focal_source: Option<String>,
    timings_ms: BTreeMap<String, f64>,
    /// The whole query report, as `localizer query --report` writes it.
    #[serde(skip_serializing_if = "Option::is_none")]
    report: Option<QueryReport>,
}

#[derive(Serialize)]
struct PoseAnswer {
    qvec: [f64; 4],
    tvec: [f64; 3],
    center: [f64; 3],
}

impl Answer {
    fn refused(name: &str, why: String) -> Answer {
        Answer { name: name.to_string(), localized: false, failure: Some(why), pose: None, inliers: None, mean_reprojection_error_px: None, focal_px: None, focal_source: None, timings_ms: BTreeMap::new(), report: None }
    }

    fn of(report: QueryReport, pose: Option<shared::geometry::Pose>) -> Answer {
        Answer {
            name: report.name.clone(),
            localized: report.localized,
            failure: report.failure.clone(),
            pose: pose.map(|p| {
                let c = p.center();
                PoseAnswer { qvec: p.qvec(), tvec: p.tvec(), center: [c.x, c.y, c.z] }
            }),
            inliers: report.localized.then_some(report.counts.final_inliers),
            mean_reprojection_error_px: report.mean_reprojection_error_px,
            focal_px: Some(report.focal_px),
            focal_source: Some(report.focal_source.clone()),
            timings_ms: report.timings_ms.clone(),
            report: Some(report),
        }
    }
}

/// One request for the worker.
struct Job {
    name: String,
    bytes: Bytes,
    camera: Option<shared::camera::Camera>,
    reply: oneshot::Sender<(StatusCode, Answer)>,
}

#[derive(Default)]
struct Metrics {
    by_status: BTreeMap<u16, u64>,
    /// The latest latencies (seconds) of `POST /localize`, for the quantiles.
    latencies: VecDeque<f64>,
}

const LATENCY_WINDOW: usize = 1024;

struct AppState {
    jobs: mpsc::Sender<Job>,
    metrics: Mutex<Metrics>,
    health: serde_json::Value,
    started: Instant,
    timeout: Duration,
    max_pixels: u64,
}

pub fn run(args: ServeArgs) -> Result<()> {
    anyhow::ensure!(args.queue >= 1, "--queue must be at least 1");
    anyhow::ensure!(args.timeout_s > 0.0 && args.timeout_s.is_finite(), "--timeout-s must be a positive number of seconds");
    let pipeline = Pipeline::load(&args.pipeline, None)?;
    let map = &pipeline.map;
    let health = serde_json::json!({
        "map": args.pipeline.map_path().display().to_string(),
        "images": map.catalog.images.len(),
        "registered_images": map.catalog.images.iter().filter(|im| im.pose.is_some()).count(),
        "points": map.table_rows.get("points3d").copied().unwrap_or(0),
        "models": pipeline.models.records.iter().map(|r| serde_json::json!({"name": r.describe(), "task": r.task, "sha256": r.sha256})).collect::<Vec<_>>(),
    });
    let (jobs, queue) = mpsc::channel::<Job>(args.queue);
    let worker = std::thread::Builder::new().name("localize".into()).spawn(move || work(pipeline, queue)).context("cannot start the worker thread")?;
    let state = Arc::new(AppState { jobs, metrics: Mutex::new(Metrics::default()), health, started: Instant::now(), timeout: Duration::from_secs_f64(args.timeout_s), max_pixels: args.max_pixels });
    let app = Router::new()
        .route("/localize", post(localize))
        .route("/health", get(health_handler))
        .route("/metrics", get(metrics_handler))
        .layer(DefaultBodyLimit::max(args.max_body_mib * 1024 * 1024))
        .with_state(state);

    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().context("cannot start the async runtime")?;
    runtime.block_on(async {
        let listener = tokio::net::TcpListener::bind(args.listen).await.with_context(|| format!("cannot listen on {}", args.listen))?;
        let address = listener.local_addr()?;
        eprintln!("listening on http://{address} (queue {}, time limit {} s); POST /localize, GET /health, GET /metrics", args.queue, args.timeout_s);
        axum::serve(listener, app).with_graceful_shutdown(shutdown_signal()).await.context("the server stopped")
    })?;
    // The router (and with it the queue's sender) is gone: the worker finishes and stops.
    drop(runtime);
    let _ = worker.join();
    eprintln!("stopped");
    Ok(())
}

async fn shutdown_signal() {
    let interrupt = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    let terminate = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    tokio::select! { _ = interrupt => {}, _ = terminate => {} }
    eprintln!("shutting down: finishing the requests in flight");
}

/// The worker: one localization at a time, in arrival order. The query goes through
/// `localizer query`'s own code (from a file, so that EXIF is read the same way).
fn work(pipeline: Pipeline, mut queue: mpsc::Receiver<Job>) {
    // A folder for the queries being localized, removed when the worker stops.
    let dir = match tempfile::Builder::new().prefix("semloc-serve-").tempdir() {
        Ok(d) => d,
        Err(e) => {
            eprintln!("error: cannot create a folder for the queries: {e}");
            return;
        }
    };
    let hidden = indicatif::ProgressBar::hidden();
    while let Some(job) = queue.blocking_recv() {
        let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| -> Result<(StatusCode, Answer)> {
            let path = dir.path().join(&job.name);
            std::fs::write(&path, &job.bytes).with_context(|| format!("cannot write {}", path.display()))?;
            let mut intrinsics = pipeline.intrinsics.clone();
            if let Some(camera) = job.camera.clone() {
                intrinsics.insert(job.name.clone(), camera);
            }
            let result = pipeline.run(&intrinsics, None).localize_file(&job.name, &path, &hidden);
            let _ = std::fs::remove_file(&path);
            Ok(match result? {
                Ok((report, pose)) => {
                    let status = if report.localized { StatusCode::OK } else { StatusCode::UNPROCESSABLE_ENTITY };
                    (status, Answer::of(report, pose))
                }
                // The message names the request, not the worker's temporary file.
                Err(BadInput(why)) => (StatusCode::BAD_REQUEST, Answer::refused(&job.name, why.replace(&path.display().to_string(), &job.name))),
            })
        }));
        let answer = match outcome {
            Ok(Ok(answer)) => answer,
            Ok(Err(e)) => (StatusCode::INTERNAL_SERVER_ERROR, Answer::refused(&job.name, format!("{e:#}"))),
            Err(panic) => {
                let why = panic.downcast_ref::<String>().cloned().or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string())).unwrap_or_else(|| "unknown".into());
                (StatusCode::INTERNAL_SERVER_ERROR, Answer::refused(&job.name, format!("internal error (a panic: {why}); the server goes on")))
            }
        };
        let _ = job.reply.send(answer);
    }
}

/// A file name for the query: the name given (its last component), else `query`.
fn query_name(given: Option<&str>) -> String {
    given.and_then(|n| std::path::Path::new(n).file_name()).map(|n| n.to_string_lossy().into_owned()).filter(|n| !n.is_empty() && n != "." && n != "..").unwrap_or_else(|| "query".into())
}

fn json_response(status: StatusCode, answer: &Answer) -> Response {
    (status, [(header::CONTENT_TYPE, "application/json")], serde_json::to_string_pretty(answer).unwrap_or_default() + "\n").into_response()
}

async fn localize(State(state): State<Arc<AppState>>, request: Request) -> Response {
    let started = Instant::now();
    let length = request.headers().get(header::CONTENT_LENGTH).and_then(|v| v.to_str().ok()).and_then(|v| v.parse::<u64>().ok()).unwrap_or(0);
    let (status, answer) = localize_inner(&state, request).await;
    let seconds = started.elapsed().as_secs_f64();
    {
        let mut m = state.metrics.lock().unwrap_or_else(|p| p.into_inner());
        *m.by_status.entry(status.as_u16()).or_default() += 1;
        m.latencies.push_back(seconds);
        if m.latencies.len() > LATENCY_WINDOW {
            m.latencies.pop_front();
        }
    }
    eprintln!("{} POST /localize {} bytes {} {:.1} ms {}", chrono::Utc::now().to_rfc3339_opts(chrono::SecondsFormat::Millis, true), length, status.as_u16(), seconds * 1e3, answer.name);
    json_response(status, &answer)
}

async fn localize_inner(state: &AppState, request: Request) -> (StatusCode, Answer) {
    let content_type = request.headers().get(header::CONTENT_TYPE).and_then(|v| v.to_str().ok()).unwrap_or("").to_ascii_lowercase();
    let name_header = request.headers().get("x-image-name").and_then(|v| v.to_str().ok()).map(str::to_string);
    let (bytes, camera_line, name) = if content_type.starts_with("multipart/form-data") {
        match read_multipart(request).await {
            Ok(parts) => parts,
            Err(e) => return e,
        }
    } else if content_type.starts_with("image/") || content_type.starts_with("application/octet-stream") {
        match Bytes::from_request(request, &()).await {
            Ok(b) => (b, None, name_header),
            Err(e) => return body_error(e.status(), e.body_text()),
        }
    } else {
        let shown = if content_type.is_empty() { "none".to_string() } else { content_type };
        return (StatusCode::UNSUPPORTED_MEDIA_TYPE, Answer::refused("", format!("content type {shown}: send the image as the body (image/jpeg, image/png, image/tiff or application/octet-stream) or as the field `image` of multipart/form-data")));
    };
    let name = query_name(name.as_deref());
    if bytes.is_empty() {
        return (StatusCode::BAD_REQUEST, Answer::refused(&name, "empty body: send the image file as the body".into()));
    }
    let (width, height) = match shared::image::image_dimensions(&bytes) {
        Ok(d) => d,
        Err(why) => return (StatusCode::BAD_REQUEST, Answer::refused(&name, format!("cannot read the image ({} bytes): {why}", bytes.len()))),
    };
    if width as u64 * height as u64 > state.max_pixels {
        return (StatusCode::PAYLOAD_TOO_LARGE, Answer::refused(&name, format!("the image is {width} x {height} pixels, more than the limit of {} (--max-pixels); it was not decoded", state.max_pixels)));
    }
    let camera = match camera_line.as_deref().map(str::trim).filter(|l| !l.is_empty()) {
        Some(line) => {
            let fields: Vec<String> = line.split_whitespace().map(str::to_string).collect();
            match shared::camera::parse_camera(&fields) {
                Ok(c) => Some(c),
                Err(why) => return (StatusCode::BAD_REQUEST, Answer::refused(&name, format!("bad camera '{line}': {why} (expected `MODEL width height params...`)"))),
            }
        }
        None => None,
    };
    let (reply, answer) = oneshot::channel();
    match state.jobs.try_send(Job { name: name.clone(), bytes, camera, reply }) {
        Ok(()) => {}
        Err(mpsc::error::TrySendError::Full(_)) => return (StatusCode::SERVICE_UNAVAILABLE, Answer::refused(&name, "the queue is full: try again shortly".into())),
        Err(mpsc::error::TrySendError::Closed(_)) => return (StatusCode::SERVICE_UNAVAILABLE, Answer::refused(&name, "the server is shutting down".into())),
    }
    match tokio::time::timeout(state.timeout, answer).await {
        Ok(Ok(answer)) => answer,
        Ok(Err(_)) => (StatusCode::INTERNAL_SERVER_ERROR, Answer::refused(&name, "the worker stopped".into())),
        Err(_) => (StatusCode::GATEWAY_TIMEOUT, Answer::refused(&name, format!("not done within the time limit of {:.0} s", state.timeout.as_secs_f64()))),
    }
}

fn body_error(status: StatusCode, text: String) -> (StatusCode, Answer) {
    let status = if status == StatusCode::PAYLOAD_TOO_LARGE { status } else { StatusCode::BAD_REQUEST };
    let why = if status == StatusCode::PAYLOAD_TOO_LARGE { format!("the body is larger than the limit (--max-body-mib): {text}") } else { format!("cannot read the body: {text}") };
    (status, Answer::refused("", why))
}

/// The fields `image`, `camera` and `name` of a multipart body.
async fn read_multipart(request: Request) -> std::result::Result<(Bytes, Option<String>, Option<String>), (StatusCode, Answer)> {
    let mut multipart = Multipart::from_request(request, &()).await.map_err(|e| body_error(e.status(), e.body_text()))?;
    let (mut image, mut camera, mut name) = (None, None, None);
    loop {
        let field = match multipart.next_field().await {
            Ok(Some(f)) => f,
            Ok(None) => break,
            Err(e) => return Err(body_error(e.status(), e.body_text())),
        };
        let field_name = field.name().unwrap_or("").to_string();
        let file_name = field.file_name().map(str::to_string);
        let data = field.bytes().await.map_err(|e| body_error(e.status(), e.body_text()))?;
        match field_name.as_str() {
            "image" => {
                if name.is_none() {
                    name = file_name;
                }
                image = Some(data);
            }
            "camera" => camera = Some(String::from_utf8_lossy(&data).into_owned()),
            "name" => name = Some(String::from_utf8_lossy(&data).into_owned()),
            other => return Err((StatusCode::BAD_REQUEST, Answer::refused("", format!("unknown multipart field '{other}': send `image`, and optionally `camera` and `name`")))),
        }
    }
    let image = image.ok_or_else(|| (StatusCode::BAD_REQUEST, Answer::refused("", "the multipart body has no field `image`".into())))?;
    Ok((image, camera, name))
}

async fn health_handler(State(state): State<Arc<AppState>>, _headers: HeaderMap) -> Response {
    let mut health = state.health.clone();
    health["uptime_s"] = serde_json::json!(state.started.elapsed().as_secs_f64());
    health["status"] = serde_json::json!("ok");
    eprintln!("{} GET /health 200", chrono::Utc::now().to_rfc3339_opts(chrono::SecondsFormat::Millis, true));
    ([(header::CONTENT_TYPE, "application/json")], serde_json::to_string_pretty(&health).unwrap_or_default() + "\n").into_response()
}

async fn metrics_handler(State(state): State<Arc<AppState>>) -> Response {
    let m = state.metrics.lock().unwrap_or_else(|p| p.into_inner());
    let mut out = String::new();
    out.push_str("# HELP semloc_requests_total Requests to POST /localize, by HTTP status.\n# TYPE semloc_requests_total counter\n");
    for (status, n) in &m.by_status {
        out.push_str(&format!("semloc_requests_total{{status=\"{status}\"}} {n}\n"));
    }
    let failures: u64 = m.by_status.iter().filter(|(s, _)| **s != 200).map(|(_, n)| n).sum();
    out.push_str(&format!("# HELP semloc_failures_total Requests to POST /localize not answered 200.\n# TYPE semloc_failures_total counter\nsemloc_failures_total {failures}\n"));
    let mut sorted: Vec<f64> = m.latencies.iter().copied().collect();
    sorted.sort_by(f64::total_cmp);
    out.push_str(&format!("# HELP semloc_request_duration_seconds Latency of POST /localize over the latest {LATENCY_WINDOW} requests.\n# TYPE semloc_request_duration_seconds summary\n"));
    for q in [0.5, 0.9, 0.99] {
        if !sorted.is_empty() {
            let v = sorted[((q * (sorted.len() - 1) as f64).round() as usize).min(sorted.len() - 1)];
            out.push_str(&format!("semloc_request_duration_seconds{{quantile=\"{q}\"}} {v:.6}\n"));
        }
    }
    out.push_str(&format!("semloc_request_duration_seconds_sum {:.6}\nsemloc_request_duration_seconds_count {}\n", sorted.iter().sum::<f64>(), sorted.len()));
    out.push_str(&format!("# HELP semloc_uptime_seconds Seconds since the server started.\n# TYPE semloc_uptime_seconds gauge\nsemloc_uptime_seconds {:.3}\n", state.started.elapsed().as_secs_f64()));
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], out).into_response()
}
