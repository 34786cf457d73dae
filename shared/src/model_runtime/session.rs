//! ONNX Runtime sessions: the shared library found once, one session per model,
//! created once and reused for every image.

use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};

use ndarray::{Array4, ArrayViewD};
use ort::session::{builder::GraphOptimizationLevel, Session, SessionOutputs};
use ort::value::{TensorRef, ValueType};
use sha2::{Digest, Sha256};

use super::manifest::{ModelCatalog, ModelSpec};
use crate::{Error, Result};

/// Environment variable with the path of `libonnxruntime.so`, overriding the search.
pub const ORT_LIB_ENV: &str = "SEMLOC_ORT_LIB";
/// Environment variable with the number of ORT intra-op threads (default: all cores).
pub const ORT_THREADS_ENV: &str = "SEMLOC_ORT_THREADS";
/// Environment variable with ONNX Runtime session options, `name=0|1` comma-separated
/// ([`SessionSettings`]), for measuring them; the defaults are the measured best.
pub const ORT_OPTIONS_ENV: &str = "SEMLOC_ORT_OPTIONS";

/// How ONNX Runtime sessions are set up (docs/speed.md, "The int8 profile, as measured before XFeat", for the measurements).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SessionSettings {
    /// Intra-op threads spin while waiting for work (`spinning`).
    pub spinning: bool,
    /// Memory pattern planning (`mem_pattern`).
    pub memory_pattern: bool,
    /// The CPU execution provider's memory arena (`arena`).
    pub arena: bool,
    /// One intra-op thread pool for every session of the process instead of one each (`global_pool`).
    pub global_pool: bool,
}

impl Default for SessionSettings {
    fn default() -> Self {
        // Memory patterns are planned per input shape: with R2D2's pyramid (a new shape per
        // level) ORT planned and allocated afresh, and the second query of a run took its
        // R2D2 2.7x as long as the later ones (13 s against 4.9 s on strecha at 1024 px, INT8);
        // without them it took 7 s, and the later queries no longer (docs/speed.md).
        SessionSettings { spinning: true, memory_pattern: false, arena: true, global_pool: false }
    }
}

impl SessionSettings {
    /// The defaults, with `SEMLOC_ORT_OPTIONS` applied (unknown names are an error).
    pub fn from_env() -> Result<Self> {
        let mut s = SessionSettings::default();
        let Ok(text) = std::env::var(ORT_OPTIONS_ENV) else { return Ok(s) };
        for item in text.split(',').map(str::trim).filter(|i| !i.is_empty()) {
            let bad = || Error::Invalid(format!("{ORT_OPTIONS_ENV}: '{item}' is not NAME=0|1 with NAME one of spinning, mem_pattern, arena, global_pool"));
            let (name, value) = item.split_once('=').ok_or_else(bad)?;
            let on = match value.trim() {
                "1" | "true" => true,
                "0" | "false" => false,
                _ => return Err(bad()),
            };
            match name.trim() {
                "spinning" => s.spinning = on,
                "mem_pattern" => s.memory_pattern = on,
                "arena" => s.arena = on,
                "global_pool" => s.global_pool = on,
                _ => return Err(bad()),
            }
        }
        Ok(s)
    }
}

static SETTINGS: OnceLock<std::result::Result<SessionSettings, String>> = OnceLock::new();

fn session_settings() -> Result<SessionSettings> {
    SETTINGS.get_or_init(|| SessionSettings::from_env().map_err(|e| e.to_string())).clone().map_err(Error::Invalid)
}

static ENVIRONMENT: OnceLock<std::result::Result<ort::environment::Environment, Error>> = OnceLock::new();

/// Finds `libonnxruntime.so.*`: `SEMLOC_ORT_LIB`, else inside the project's `.venv`
/// (searched upwards from the executable and from the working directory, then at the
/// path of the checkout this crate was built from).
pub fn find_onnxruntime_library() -> Result<PathBuf> {
    if let Some(p) = std::env::var_os(ORT_LIB_ENV).filter(|v| !v.is_empty()) {
        let p = PathBuf::from(p);
        return if p.is_file() {
            Ok(p)
        } else {
            Err(Error::RuntimeMissing { reason: format!("{ORT_LIB_ENV}={} is not a file", p.display()) })
        };
    }
    for root in crate::files::search_roots() {
        if let Some(lib) = library_in_venv(&root.join(".venv")) {
            return Ok(lib);
        }
    }
    Err(Error::RuntimeMissing { reason: "no .venv with onnxruntime beside the project".into() })
}

fn library_in_venv(venv: &Path) -> Option<PathBuf> {
    let lib = venv.join("lib");
    for entry in std::fs::read_dir(&lib).ok()?.flatten() {
        let capi = entry.path().join("site-packages/onnxruntime/capi");
        let Ok(files) = std::fs::read_dir(&capi) else { continue };
        let mut found: Vec<PathBuf> = files
            .flatten()
            .map(|f| f.path())
            .filter(|p| {
                p.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| n.starts_with("libonnxruntime.so") && !n.contains("providers"))
            })
            .collect();
        found.sort();
        if let Some(p) = found.pop() {
            return Some(p);
        }
    }
    None
}

fn environment() -> Result<&'static ort::environment::Environment> {
    let env = ENVIRONMENT.get_or_init(|| {
        let lib = find_onnxruntime_library()?;
        let failed = |reason: String| Error::RuntimeLoad { path: lib.clone(), reason };
        let settings = session_settings()?;
        let mut builder = ort::init_from(&lib).map_err(|e| failed(e.to_string()))?.with_name("semloc");
        if settings.global_pool {
            let pool = ort::environment::GlobalThreadPoolOptions::default()
                .with_intra_threads(ort_threads())
                .and_then(|p| p.with_inter_threads(1))
                .and_then(|p| p.with_spin_control(settings.spinning))
                .map_err(|e| failed(format!("cannot set up ONNX Runtime's thread pool: {e}")))?;
            builder = builder.with_global_thread_pool(pool);
        }
        builder.build().map_err(|e| failed(format!("cannot start ONNX Runtime: {e}")))
    });
    // The failure is kept for the process's life; each caller gets its own copy.
    env.as_ref().map_err(|e| match e {
        Error::RuntimeMissing { reason } => Error::RuntimeMissing { reason: reason.clone() },
        Error::RuntimeLoad { path, reason } => Error::RuntimeLoad { path: path.clone(), reason: reason.clone() },
        other => Error::Invalid(other.to_string()),
    })
}

/// Intra-op threads for each session. Networks run one at a time, so ORT may use every
/// core; the CPU stages around them run on rayon between network calls, not during.
pub fn ort_threads() -> usize {
    std::env::var(ORT_THREADS_ENV)
        .ok()
        .and_then(|v| v.parse().ok())
        .filter(|&n: &usize| n > 0)
        .unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1))
}

/// Hex sha256 of a byte string.
pub fn sha256_hex(bytes: &[u8]) -> String {
    let digest = Sha256::digest(bytes);
    digest.iter().map(|b| format!("{b:02x}")).collect()
}

/// Shape of one graph input or output; -1 for a dynamic dimension.
#[derive(Clone, Debug)]
pub struct TensorInfo {
    pub name: String,
    pub shape: Vec<i64>,
}

/// One loaded network. `run` takes `&self`: the session sits behind a mutex because
/// ORT sessions need exclusive access while running.
pub struct OnnxModel {
    pub spec: ModelSpec,
    pub path: PathBuf,
    pub sha256: String,
    pub input: TensorInfo,
    pub outputs: Vec<TensorInfo>,
    session: Mutex<Session>,
}

impl std::fmt::Debug for OnnxModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OnnxModel").field("name", &self.spec.name).field("path", &self.path).finish()
    }
}

/// The outputs of one run, looked up by role through the manifest's `outputs` remapping.
pub struct ModelOutputs<'a> {
    model: &'a OnnxModel,
    outputs: SessionOutputs<'a>,
}

impl ModelOutputs<'_> {
    pub fn get(&self, role: &str) -> Result<ArrayViewD<'_, f32>> {
        let name = self.model.spec.output_name(role);
        let value = self.outputs.get(name).ok_or_else(|| self.model.contract(format!("no output named '{name}'")))?;
        value
            .try_extract_array::<f32>()
            .map_err(|e| self.model.contract(format!("output '{name}' is not a float32 tensor: {e}")))
    }

    /// The only output, for single-output tasks.
    pub fn single(&self) -> Result<ArrayViewD<'_, f32>> {
        let name = &self.model.outputs[0].name;
        self.get(name)
    }
}

impl OnnxModel {
    /// Loads the model file named by `spec`, checking its sha256 and its input contract.
    pub fn load(catalog: &ModelCatalog, spec: &ModelSpec) -> Result<Self> {
        let path = catalog.path_of(spec);
        let bytes = std::fs::read(&path).map_err(|e| Error::ModelContract {
            name: spec.name.clone(),
            path: path.clone(),
            reason: format!("cannot read the model file: {e}"),
        })?;
        let actual = sha256_hex(&bytes);
        if !actual.eq_ignore_ascii_case(spec.sha256.trim()) {
            return Err(Error::ModelHash {
                name: spec.name.clone(),
                path,
                expected: spec.sha256.clone(),
                actual,
            });
        }
        let runtime_err = |e: ort::Error| Error::Runtime { name: spec.name.clone(), reason: e.to_string() };
        let settings = session_settings()?;
        let mut builder = Session::builder(environment()?)
            .map_err(runtime_err)?
            .with_optimization_level(GraphOptimizationLevel::All)
            .map_err(|e| runtime_err(e.into()))?
            .with_memory_pattern(settings.memory_pattern)
            .map_err(|e| runtime_err(e.into()))?
            .with_execution_providers([ort::ep::CPU::default().with_arena_allocator(settings.arena).build()])
            .map_err(|e| runtime_err(e.into()))?;
        if !settings.global_pool {
            builder = builder
                .with_intra_threads(ort_threads())
                .map_err(|e| runtime_err(e.into()))?
                .with_inter_threads(1)
                .map_err(|e| runtime_err(e.into()))?
                .with_intra_op_spinning(settings.spinning)
                .map_err(|e| runtime_err(e.into()))?;
        }
        let session = builder
            .commit_from_memory(&bytes)
            .map_err(|e| Error::ModelContract {
                name: spec.name.clone(),
                path: path.clone(),
                reason: format!("ONNX Runtime cannot load it: {e}"),
            })?;
        let info = |name: &str, ty: &ValueType| TensorInfo {
            name: name.to_string(),
            shape: ty.tensor_shape().map(|s| s.to_vec()).unwrap_or_default(),
        };
        let inputs: Vec<TensorInfo> = session.inputs().iter().map(|o| info(o.name(), o.dtype())).collect();
        let outputs: Vec<TensorInfo> = session.outputs().iter().map(|o| info(o.name(), o.dtype())).collect();
        let model = OnnxModel {
            spec: spec.clone(),
            path,
            sha256: actual,
            input: inputs.first().cloned().unwrap_or(TensorInfo { name: String::new(), shape: vec![] }),
            outputs,
            session: Mutex::new(session),
        };
        if inputs.len() != 1 {
            return Err(model.contract(format!("expected one input (an RGB image), found {}", inputs.len())));
        }
        let s = &model.input.shape;
        if s.len() != 4 || (s[1] != 3 && s[1] != -1) {
            return Err(model.contract(format!("input '{}' has shape {s:?}; expected [1, 3, H, W]", model.input.name)));
        }
        Ok(model)
    }

    pub fn name(&self) -> &str {
        &self.spec.name
    }

    pub fn contract(&self, reason: String) -> Error {
        Error::ModelContract { name: self.spec.name.clone(), path: self.path.clone(), reason }
    }

    pub fn output_info(&self, role: &str) -> Option<&TensorInfo> {
        let name = self.spec.output_name(role);
        self.outputs.iter().find(|o| o.name == name)
    }

    /// Checks that the graph has an output for `role` of the given rank, and returns it.
    pub fn require_output(&self, role: &str, rank: usize) -> Result<&TensorInfo> {
        let info = self.output_info(role).ok_or_else(|| {
            let names: Vec<&str> = self.outputs.iter().map(|o| o.name.as_str()).collect();
            self.contract(format!(
                "the {} task needs an output '{}' but the graph has {names:?} (map it with `outputs = {{ {role} = \"...\" }}` in the manifest)",
                self.spec.task.as_str(),
                self.spec.output_name(role)
            ))
        })?;
        if info.shape.len() != rank {
            return Err(self.contract(format!("output '{}' has rank {} (shape {:?}); expected rank {rank}", info.name, info.shape.len(), info.shape)));
        }
        Ok(info)
    }

    /// Runs the network on one NCHW input and hands the outputs to `read` while they are borrowed
    /// (full-resolution descriptor maps are large: they are read in place, not copied).
    pub fn run<R>(&self, input: &Array4<f32>, read: impl FnOnce(&ModelOutputs<'_>) -> Result<R>) -> Result<R> {
        let mut session = self.session.lock().map_err(|_| self.contract("session poisoned by an earlier panic".into()))?;
        let tensor = TensorRef::from_array_view(input.view())
            .map_err(|e| Error::Runtime { name: self.spec.name.clone(), reason: e.to_string() })?;
        let outputs = session
            .run(ort::inputs![self.input.name.as_str() => tensor])
            .map_err(|e| Error::Runtime { name: self.spec.name.clone(), reason: e.to_string() })?;
        let wrapped = ModelOutputs { model: self, outputs };
        read(&wrapped)
    }
}
