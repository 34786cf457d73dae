//! `localizer serve`: the query pipeline behind HTTP, with the bundle and the networks
//! loaded once.
//!
//! - `POST /localize`: the image as the body (`image/*` or `application/octet-stream`),
//!   or `multipart/form-data` with a field `image` and optional fields `camera`
//!   (`MODEL width height params...`, used as given), `name` and `near` (a position
//!   prior `X,Y[,Z],R` in the map's frame, as `--near`; a raw body gives it as the header
//!   `x-near`; without one the server's `--near`, if any, applies) and `geolocation`
//!   (`LAT,LON,ACCURACY` from the browser, header `x-geolocation`: on a georeferenced
//!   map, a horizontal prior around it, as a photo's EXIF GPS fix gives one). A given
//!   `near` wins over a geolocation, a geolocation over the photo's own fix. The answer is JSON
//!   ([`Answer`]). Status codes: 200 localized; 400 unreadable image or bad camera line;
//!   413 body or decoded image too large; 415 another content type; 422 read but not
//!   localized (the reason is in the answer); 500 a failure of the machinery (a panic
//!   included: the server answers it and serves the next request); 503 the queue is full;
//!   504 the per-request time limit passed.
//!   With `?wait=false` the answer is 202 at once, with the request's `id` and its place
//!   in the queue, and the result is fetched from `GET /localize/{id}`.
//! - `GET /localize/{id}`: a request's state: waiting (with how many are ahead of it),
//!   running, or finished with its status and answer (the latest 16 answers are kept).
//! - `GET /localize/{id}/matches.png`: the query beside its best candidate with the
//!   matches SCC kept (cyan) and removed (red), as `localizer query --viz` draws it, made
//!   on request.
//! - `GET /`: the field page (a photo from a phone to a place on the plan;
//!   [`crate::field`]); `GET /map/overview`: the plan view it draws, computed at start.
//! - `GET /health`: the map, its image and point counts, the models and their hashes, uptime.
//! - `GET /metrics`: requests by status, failures, a latency histogram and the uptime, in
//!   the OpenMetrics text format ([`crate::metrics`]).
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
use axum::extract::{DefaultBodyLimit, FromRequest, Multipart, Path, Request, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::Router;
use clap::Args;
use serde::Serialize;
use tokio::sync::{mpsc, oneshot};

use crate::field::{plan_camera, MapOverview, PlanCamera};
use crate::metrics::ServeMetrics;
use crate::query::PipelineArgs;
use shared::localization::{BadInput, Localized, Localizer, QueryOutputs, QueryReport, SccMatches};
use shared::plan::PlanFrame;
use shared::georeference::GpsFix;
use shared::localization::QueryPrior;
use shared::retrieval::PositionPrior;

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
#[derive(Clone, Serialize)]
struct Answer {
    /// The request's number, for `GET /localize/{id}` (none for one refused before it was
    /// queued).
    #[serde(skip_serializing_if = "Option::is_none")]
    id: Option<u64>,
    name: String,
    localized: bool,
    /// Why not, when not localized (or the request was refused).
    #[serde(skip_serializing_if = "Option::is_none")]
    failure: Option<String>,
    /// World-to-camera rotation (qw, qx, qy, qz) and translation, and the camera centre.
    #[serde(skip_serializing_if = "Option::is_none")]
    pose: Option<PoseAnswer>,
    /// Where the camera stands on the plan of `GET /map/overview`, and its heading.
    #[serde(skip_serializing_if = "Option::is_none")]
    plan: Option<PlanCamera>,
    /// The matches picture, when a candidate was kept, and the map image it shows.
    #[serde(skip_serializing_if = "Option::is_none")]
    matches_png: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    best_candidate: Option<String>,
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

#[derive(Clone, Serialize)]
struct PoseAnswer {
    qvec: [f64; 4],
    tvec: [f64; 3],
    center: [f64; 3],
}

impl Answer {
    fn refused(name: &str, why: String) -> Answer {
        Answer { id: None, name: name.to_string(), localized: false, failure: Some(why), pose: None, plan: None, matches_png: None, best_candidate: None, inliers: None, mean_reprojection_error_px: None, focal_px: None, focal_source: None, timings_ms: BTreeMap::new(), report: None }
    }

    fn of(id: u64, report: QueryReport, pose: Option<shared::geometry::Pose>, frame: &PlanFrame, matches: Option<&SccMatches>) -> Answer {
        Answer {
            id: Some(id),
            plan: pose.as_ref().map(|p| plan_camera(frame, &report.name, p)),
            matches_png: matches.map(|_| format!("/localize/{id}/matches.png")),
            best_candidate: matches.map(|m| m.database_name.clone()),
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
    id: u64,
    name: String,
    bytes: Bytes,
    camera: Option<shared::camera::Camera>,
    prior: Option<PositionPrior>,
    geolocation: Option<GpsFix>,
    reply: oneshot::Sender<(StatusCode, Answer)>,
}

/// How many finished requests are kept for `GET /localize/{id}` and their pictures: a
/// few pages' latest answers (each keeps its query's file, a few MB).
const KEPT_ANSWERS: usize = 16;

/// A finished request.
struct Finished {
    status: StatusCode,
    answer: Answer,
    /// The query's file and the lines of its matches picture, drawn on request.
    query: Bytes,
    matches: Option<SccMatches>,
}

/// Where each request is: the queue in order, the one being localized, the latest answers.
#[derive(Default)]
struct Board {
    next_id: u64,
    waiting: VecDeque<u64>,
    running: Option<u64>,
    finished: VecDeque<(u64, Arc<Finished>)>,
}

enum JobState {
    Waiting { ahead: usize },
    Running,
    Finished(Arc<Finished>),
    Unknown,
}

impl Board {
    fn state(&self, id: u64) -> JobState {
        if let Some(i) = self.waiting.iter().position(|&w| w == id) {
            return JobState::Waiting { ahead: i + self.running.is_some() as usize };
        }
        if self.running == Some(id) {
            return JobState::Running;
        }
        self.finished.iter().find(|(f, _)| *f == id).map_or(JobState::Unknown, |(_, f)| JobState::Finished(f.clone()))
    }

    fn start(&mut self, id: u64) {
        self.waiting.retain(|&w| w != id);
        self.running = Some(id);
    }

    fn finish(&mut self, id: u64, finished: Finished) {
        if self.running == Some(id) {
            self.running = None;
        }
        self.finished.push_back((id, Arc::new(finished)));
        while self.finished.len() > KEPT_ANSWERS {
            self.finished.pop_front();
        }
    }
}

fn lock(board: &Mutex<Board>) -> std::sync::MutexGuard<'_, Board> {
    board.lock().unwrap_or_else(|p| p.into_inner())
}

struct AppState {
    jobs: mpsc::Sender<Job>,
    board: Arc<Mutex<Board>>,
    /// `GET /map/overview`'s body.
    overview: Bytes,
    metrics: ServeMetrics,
    health: serde_json::Value,
    started: Instant,
    timeout: Duration,
    max_pixels: u64,
}

pub fn run(args: ServeArgs) -> Result<()> {
    anyhow::ensure!(args.queue >= 1, "--queue must be at least 1");
    anyhow::ensure!(args.timeout_s > 0.0 && args.timeout_s.is_finite(), "--timeout-s must be a positive number of seconds");
    let (localizer, intrinsics) = crate::query::load(&args.pipeline, None)?;
    let default_prior = args.pipeline.prior();
    let map = &localizer.map;
    let health = serde_json::json!({
        "map": args.pipeline.map_path().display().to_string(),
        "images": map.catalog.images.len(),
        "registered_images": map.catalog.images.iter().filter(|im| im.pose.is_some()).count(),
        "points": map.table_rows.get("points3d").copied().unwrap_or(0),
        // How retrieval searches: the descriptors held in memory, or their sign codes.
        "retrieval": if map.catalog.retrieval_codes.is_some() { "codes" } else { "exact" },
        // Where the map's east-north-up frame is on the Earth (null: not georeferenced,
        // so a geolocation cannot be used).
        "geodetic_origin": map.catalog.geodetic_origin(),
        "models": localizer.models.records.iter().map(|r| serde_json::json!({"name": r.describe(), "task": r.task, "sha256": r.sha256})).collect::<Vec<_>>(),
    });
    let map_name = args.pipeline.map_path().file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let overview = MapOverview::compute(map, &map_name)?;
    let frame = overview.frame;
    let overview = Bytes::from(serde_json::to_vec(&overview).context("cannot write the map's plan view")?);
    let (jobs, queue) = mpsc::channel::<Job>(args.queue);
    let board = Arc::new(Mutex::new(Board::default()));
    let worker_board = board.clone();
    let worker = std::thread::Builder::new().name("localize".into()).spawn(move || work(localizer, intrinsics, default_prior, frame, queue, &worker_board)).context("cannot start the worker thread")?;
    let state = Arc::new(AppState { jobs, board, overview, metrics: ServeMetrics::new(), health, started: Instant::now(), timeout: Duration::from_secs_f64(args.timeout_s), max_pixels: args.max_pixels });
    let app = Router::new()
        .route("/", get(page_handler))
        .route("/map/overview", get(overview_handler))
        .route("/localize", post(localize))
        .route("/localize/{id}", get(job_handler))
        .route("/localize/{id}/matches.png", get(matches_handler))
        .route("/health", get(health_handler))
        .route("/metrics", get(metrics_handler))
        .layer(DefaultBodyLimit::max(args.max_body_mib * 1024 * 1024))
        .with_state(state);

    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().context("cannot start the async runtime")?;
    runtime.block_on(async {
        let listener = tokio::net::TcpListener::bind(args.listen).await.with_context(|| format!("cannot listen on {}", args.listen))?;
        let address = listener.local_addr()?;
        eprintln!("listening on http://{address} (queue {}, time limit {} s); the field page at /, POST /localize, GET /health, GET /metrics", args.queue, args.timeout_s);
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
fn work(
    localizer: Localizer,
    given_intrinsics: BTreeMap<String, shared::camera::Camera>,
    default_prior: Option<QueryPrior>,
    frame: PlanFrame,
    mut queue: mpsc::Receiver<Job>,
    board: &Mutex<Board>,
) {
    // A folder for the queries being localized, removed when the worker stops.
    let dir = match tempfile::Builder::new().prefix("semloc-serve-").tempdir() {
        Ok(d) => d,
        Err(e) => {
            eprintln!("error: cannot create a folder for the queries: {e}");
            return;
        }
    };
    while let Some(job) = queue.blocking_recv() {
        lock(board).start(job.id);
        let mut matches = None;
        let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| -> Result<(StatusCode, Answer)> {
            let path = dir.path().join(&job.name);
            std::fs::write(&path, &job.bytes).with_context(|| format!("cannot write {}", path.display()))?;
            let mut intrinsics = given_intrinsics.clone();
            if let Some(camera) = job.camera.clone() {
                intrinsics.insert(job.name.clone(), camera);
            }
            // A region the request gives, else its geolocation, else the server's --near;
            // without any, the photo's own EXIF fix (in localize_file).
            let (mut geolocation_note, mut prior) = (None, job.prior.map(QueryPrior::given));
            if let (None, Some(fix)) = (&prior, job.geolocation) {
                match localizer.fix_prior(fix, true) {
                    Ok(p) => prior = Some(p),
                    Err(why) => geolocation_note = Some(why),
                }
            }
            let prior = prior.as_ref().or(default_prior.as_ref());
            let mut result = localizer.localize_file(&job.name, &path, &intrinsics, prior, QueryOutputs { pictures: None, keep_matches: true });
            if let (Ok(Ok(localized)), Some(note)) = (&mut result, geolocation_note) {
                localized.notes.push(format!("{}: {note}", job.name));
                localized.report.prior_note = Some(note);
            }
            let _ = std::fs::remove_file(&path);
            Ok(match result? {
                Ok(Localized { report, pose, matches: m, notes }) => {
                    for note in notes {
                        eprintln!("{note}");
                    }
                    let status = if report.localized { StatusCode::OK } else { StatusCode::UNPROCESSABLE_ENTITY };
                    matches = m;
                    (status, Answer::of(job.id, report, pose, &frame, matches.as_ref()))
                }
                // The message names the request, not the worker's temporary file.
                Err(BadInput(why)) => (StatusCode::BAD_REQUEST, Answer::refused(&job.name, why.replace(&path.display().to_string(), &job.name))),
            })
        }));
        let (status, mut answer) = match outcome {
            Ok(Ok(answer)) => answer,
            Ok(Err(e)) => (StatusCode::INTERNAL_SERVER_ERROR, Answer::refused(&job.name, format!("{e:#}"))),
            Err(panic) => {
                let why = panic.downcast_ref::<String>().cloned().or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string())).unwrap_or_else(|| "unknown".into());
                (StatusCode::INTERNAL_SERVER_ERROR, Answer::refused(&job.name, format!("internal error (a panic: {why}); the server goes on")))
            }
        };
        answer.id = Some(job.id);
        lock(board).finish(job.id, Finished { status, answer: answer.clone(), query: job.bytes, matches });
        // A request that does not wait (`?wait=false`) has dropped its receiver.
        let _ = job.reply.send((status, answer));
    }
}

/// A file name for the query: the name given (its last component), else `query`.
fn query_name(given: Option<&str>) -> String {
    given.and_then(|n| std::path::Path::new(n).file_name()).map(|n| n.to_string_lossy().into_owned()).filter(|n| !n.is_empty() && n != "." && n != "..").unwrap_or_else(|| "query".into())
}

/// A JSON body: an [`Answer`], or the small objects of the other endpoints.
fn json_response(status: StatusCode, body: &impl Serialize) -> Response {
    (status, [(header::CONTENT_TYPE, "application/json")], serde_json::to_string_pretty(body).unwrap_or_default() + "\n").into_response()
}

async fn localize(State(state): State<Arc<AppState>>, request: Request) -> Response {
    let started = Instant::now();
    let length = request.headers().get(header::CONTENT_LENGTH).and_then(|v| v.to_str().ok()).and_then(|v| v.parse::<u64>().ok()).unwrap_or(0);
    let wait = !request.uri().query().is_some_and(|q| q.split('&').any(|kv| kv == "wait=false"));
    let (status, answer) = localize_inner(&state, request, wait).await;
    let seconds = started.elapsed().as_secs_f64();
    state.metrics.record(status.as_u16(), seconds);
    eprintln!("{} POST /localize {} bytes {} {:.1} ms {}", now(), length, status.as_u16(), seconds * 1e3, answer.name);
    if status == StatusCode::ACCEPTED {
        // Queued without waiting: where it stands, to be asked again at `GET /localize/{id}`.
        let id = answer.id.unwrap_or_default();
        let body = match lock(&state.board).state(id) {
            JobState::Waiting { ahead } => serde_json::json!({"id": id, "name": answer.name, "state": "waiting", "ahead": ahead}),
            _ => serde_json::json!({"id": id, "name": answer.name, "state": "running"}),
        };
        return json_response(status, &body);
    }
    json_response(status, &answer)
}

fn now() -> String {
    chrono::Utc::now().to_rfc3339_opts(chrono::SecondsFormat::Millis, true)
}

/// The request's answer; with `wait` false, 202 and an answer holding only its id and
/// name once it is queued.
async fn localize_inner(state: &AppState, request: Request, wait: bool) -> (StatusCode, Answer) {
    let content_type = request.headers().get(header::CONTENT_TYPE).and_then(|v| v.to_str().ok()).unwrap_or("").to_ascii_lowercase();
    let header_text = |headers: &HeaderMap, name: &str| headers.get(name).and_then(|v| v.to_str().ok()).map(str::to_string);
    let (name_header, near_header, geolocation_header) = (header_text(request.headers(), "x-image-name"), header_text(request.headers(), "x-near"), header_text(request.headers(), "x-geolocation"));
    let Upload { image: bytes, camera: camera_line, name, near, geolocation } = if content_type.starts_with("multipart/form-data") {
        match read_multipart(request).await {
            Ok(parts) => parts,
            Err(e) => return e,
        }
    } else if content_type.starts_with("image/") || content_type.starts_with("application/octet-stream") {
        match Bytes::from_request(request, &()).await {
            Ok(b) => Upload { image: b, camera: None, name: name_header, near: near_header, geolocation: geolocation_header },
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
    let (prior, geolocation) = match (optional_field::<PositionPrior>(near.as_deref()), optional_field::<GpsFix>(geolocation.as_deref())) {
        (Ok(prior), Ok(geolocation)) => (prior, geolocation),
        (Err(why), _) | (_, Err(why)) => return (StatusCode::BAD_REQUEST, Answer::refused(&name, why)),
    };
    let (reply, answer) = oneshot::channel();
    let id = {
        // Queued under the board's lock, so that the board's order is the queue's and the
        // worker cannot start the request before the board knows it.
        let mut board = lock(&state.board);
        let id = board.next_id;
        match state.jobs.try_send(Job { id, name: name.clone(), bytes, camera, prior, geolocation, reply }) {
            Ok(()) => {}
            Err(mpsc::error::TrySendError::Full(_)) => return (StatusCode::SERVICE_UNAVAILABLE, Answer::refused(&name, "the queue is full: try again shortly".into())),
            Err(mpsc::error::TrySendError::Closed(_)) => return (StatusCode::SERVICE_UNAVAILABLE, Answer::refused(&name, "the server is shutting down".into())),
        }
        board.next_id += 1;
        board.waiting.push_back(id);
        id
    };
    let with_id = |(status, mut answer): (StatusCode, Answer)| {
        answer.id = Some(id);
        (status, answer)
    };
    if !wait {
        return with_id((StatusCode::ACCEPTED, Answer { failure: None, ..Answer::refused(&name, String::new()) }));
    }
    match tokio::time::timeout(state.timeout, answer).await {
        Ok(Ok(answer)) => answer,
        Ok(Err(_)) => with_id((StatusCode::INTERNAL_SERVER_ERROR, Answer::refused(&name, "the worker stopped".into()))),
        Err(_) => with_id((StatusCode::GATEWAY_TIMEOUT, Answer::refused(&name, format!("not done within the time limit of {:.0} s", state.timeout.as_secs_f64())))),
    }
}

/// A request's id from the path, or the answer to give for one that is not a number.
fn parse_id(text: &str) -> std::result::Result<u64, Response> {
    text.parse().map_err(|_| json_response(StatusCode::BAD_REQUEST, &serde_json::json!({"failure": format!("'{text}' is not a request id (the `id` of a POST /localize answer)")})))
}

fn unknown_id(id: u64) -> Response {
    json_response(StatusCode::NOT_FOUND, &serde_json::json!({"failure": format!("no request {id}: the server keeps the latest {KEPT_ANSWERS} answers since it started; send the image again")}))
}

/// The request named by the path and where it is now.
fn lookup(state: &AppState, id: &str) -> std::result::Result<(u64, JobState), Response> {
    let id = parse_id(id)?;
    let now = lock(&state.board).state(id);
    Ok((id, now))
}

async fn job_handler(State(state): State<Arc<AppState>>, Path(id): Path<String>) -> Response {
    let (id, state_now) = match lookup(&state, &id) {
        Ok(found) => found,
        Err(r) => return r,
    };
    let response = match state_now {
        JobState::Waiting { ahead } => json_response(StatusCode::OK, &serde_json::json!({"id": id, "state": "waiting", "ahead": ahead})),
        JobState::Running => json_response(StatusCode::OK, &serde_json::json!({"id": id, "state": "running"})),
        JobState::Finished(f) => json_response(StatusCode::OK, &serde_json::json!({"id": id, "state": "finished", "status": f.status.as_u16(), "answer": f.answer})),
        JobState::Unknown => unknown_id(id),
    };
    eprintln!("{} GET /localize/{id} {}", now(), response.status().as_u16());
    response
}

/// The SCC picture of a finished request, drawn now.
async fn matches_handler(State(state): State<Arc<AppState>>, Path(id): Path<String>) -> Response {
    let (id, state_now) = match lookup(&state, &id) {
        Ok(found) => found,
        Err(r) => return r,
    };
    let response = match state_now {
        JobState::Waiting { .. } | JobState::Running => json_response(StatusCode::CONFLICT, &serde_json::json!({"failure": format!("request {id} is not finished yet: ask again when GET /localize/{id} says finished")})),
        JobState::Unknown => unknown_id(id),
        JobState::Finished(f) if f.matches.is_none() => json_response(StatusCode::NOT_FOUND, &serde_json::json!({"failure": format!("request {id} kept no candidate image, so there are no matches to draw")})),
        JobState::Finished(f) => match tokio::task::spawn_blocking(move || draw_matches(&f)).await {
            Ok(Ok(png)) => ([(header::CONTENT_TYPE, "image/png"), (header::CACHE_CONTROL, "max-age=3600")], png).into_response(),
            Ok(Err(e)) => json_response(StatusCode::INTERNAL_SERVER_ERROR, &serde_json::json!({"failure": format!("cannot draw the matches of request {id}: {e:#}")})),
            Err(e) => json_response(StatusCode::INTERNAL_SERVER_ERROR, &serde_json::json!({"failure": format!("cannot draw the matches of request {id}: {e}")})),
        },
    };
    eprintln!("{} GET /localize/{id}/matches.png {}", now(), response.status().as_u16());
    response
}

fn draw_matches(finished: &Finished) -> Result<Vec<u8>> {
    let matches = finished.matches.as_ref().context("no matches")?;
    let query = shared::image::decode_rgb(&finished.query).map_err(|why| anyhow::anyhow!("the query no longer decodes: {why}"))?;
    let mut png = std::io::Cursor::new(Vec::new());
    matches.figure(&query)?.write_to(&mut png, image::ImageFormat::Png).context("cannot encode the picture")?;
    Ok(png.into_inner())
}

async fn page_handler() -> Response {
    eprintln!("{} GET / 200", now());
    ([(header::CONTENT_TYPE, "text/html; charset=utf-8"), (header::CACHE_CONTROL, "no-cache")], crate::field::PAGE).into_response()
}

async fn overview_handler(State(state): State<Arc<AppState>>) -> Response {
    eprintln!("{} GET /map/overview 200", now());
    ([(header::CONTENT_TYPE, "application/json")], state.overview.clone()).into_response()
}

fn body_error(status: StatusCode, text: String) -> (StatusCode, Answer) {
    let status = if status == StatusCode::PAYLOAD_TOO_LARGE { status } else { StatusCode::BAD_REQUEST };
    let why = if status == StatusCode::PAYLOAD_TOO_LARGE { format!("the body is larger than the limit (--max-body-mib): {text}") } else { format!("cannot read the body: {text}") };
    (status, Answer::refused("", why))
}

/// An optional text field of a request, parsed; `None` when absent or blank.
fn optional_field<T: std::str::FromStr>(text: Option<&str>) -> std::result::Result<Option<T>, String>
where
    T::Err: std::fmt::Display,
{
    text.map(str::trim).filter(|t| !t.is_empty()).map(|t| t.parse::<T>().map_err(|e| e.to_string())).transpose()
}

/// What a request sends: the image, and optionally its camera line, name, position prior
/// and geolocation.
struct Upload {
    image: Bytes,
    camera: Option<String>,
    name: Option<String>,
    near: Option<String>,
    geolocation: Option<String>,
}

/// The fields `image`, `camera`, `name`, `near` and `geolocation` of a multipart body.
async fn read_multipart(request: Request) -> std::result::Result<Upload, (StatusCode, Answer)> {
    let mut multipart = Multipart::from_request(request, &()).await.map_err(|e| body_error(e.status(), e.body_text()))?;
    let (mut image, mut camera, mut name, mut near, mut geolocation) = (None, None, None, None, None);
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
            "near" => near = Some(String::from_utf8_lossy(&data).into_owned()),
            "geolocation" => geolocation = Some(String::from_utf8_lossy(&data).into_owned()),
            other => return Err((StatusCode::BAD_REQUEST, Answer::refused("", format!("unknown multipart field '{other}': send `image`, and optionally `camera`, `name`, `near` and `geolocation`")))),
        }
    }
    let image = image.ok_or_else(|| (StatusCode::BAD_REQUEST, Answer::refused("", "the multipart body has no field `image`".into())))?;
    Ok(Upload { image, camera, name, near, geolocation })
}

async fn health_handler(State(state): State<Arc<AppState>>, _headers: HeaderMap) -> Response {
    let mut health = state.health.clone();
    health["uptime_s"] = serde_json::json!(state.started.elapsed().as_secs_f64());
    health["status"] = serde_json::json!("ok");
    eprintln!("{} GET /health 200", now());
    ([(header::CONTENT_TYPE, "application/json")], serde_json::to_string_pretty(&health).unwrap_or_default() + "\n").into_response()
}

async fn metrics_handler(State(state): State<Arc<AppState>>) -> Response {
    match state.metrics.encode(state.started.elapsed().as_secs_f64()) {
        Ok(text) => ([(header::CONTENT_TYPE, crate::metrics::CONTENT_TYPE)], text).into_response(),
        Err(e) => (StatusCode::INTERNAL_SERVER_ERROR, format!("the metrics could not be encoded: {e}\n")).into_response(),
    }
}
