//! The model manifest: a `models.toml` in a models directory, one `[[model]]` table per
//! network (the format of `../shared/models/models.toml`).
//!
//! ```toml
//! [[model]]
//! name = "r2d2"                 # how tools refer to it (--features r2d2)
//! file = "r2d2_WASF_N16.onnx"   # relative to the manifest
//! sha256 = "c0e6..."            # checked at load
//! task = "local_features"       # local_features | semantic_segmentation | monocular_depth | global_descriptor
//! size_multiple = 1             # pad H and W to multiples of this
//! fixed_size = [448, 640]       # or: resize to exactly (height, width)
//! decoder = "r2d2"              # local features only: r2d2 | disk | superpoint (inferred from outputs if absent)
//! outputs = { descriptors = "desc" }  # optional: role -> graph output name, when names differ
//! labels = ["road", ...]        # segmentation: one name per output channel
//! dynamic = ["car", ...]        # segmentation: classes that move (dropped by SCC)
//! ```

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// Environment variable naming the models directory when `--models` is not given.
pub const MODELS_ENV: &str = "SEMLOC_MODELS";

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Task {
    LocalFeatures,
    SemanticSegmentation,
    MonocularDepth,
    GlobalDescriptor,
}

impl Task {
    pub fn as_str(self) -> &'static str {
        match self {
            Task::LocalFeatures => "local_features",
            Task::SemanticSegmentation => "semantic_segmentation",
            Task::MonocularDepth => "monocular_depth",
            Task::GlobalDescriptor => "global_descriptor",
        }
    }
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelSpec {
    pub name: String,
    pub file: PathBuf,
    pub sha256: String,
    pub task: Task,
    #[serde(default)]
    pub size_multiple: Option<u32>,
    /// (height, width) the network requires.
    #[serde(default)]
    pub fixed_size: Option<[u32; 2]>,
    #[serde(default)]
    pub decoder: Option<String>,
    #[serde(default)]
    pub outputs: BTreeMap<String, String>,
    #[serde(default)]
    pub labels: Vec<String>,
    #[serde(default)]
    pub dynamic: Vec<String>,
    #[serde(default)]
    pub source: Option<String>,
    #[serde(default)]
    pub license: Option<String>,
}

impl ModelSpec {
    /// The graph output name that plays `role` (the role itself unless remapped).
    pub fn output_name<'a>(&'a self, role: &'a str) -> &'a str {
        self.outputs.get(role).map(String::as_str).unwrap_or(role)
    }
}

#[derive(Deserialize)]
struct ManifestFile {
    #[serde(default)]
    model: Vec<ModelSpec>,
}

/// The models of one directory, as its manifest describes them.
#[derive(Clone, Debug)]
pub struct ModelCatalog {
    pub dir: PathBuf,
    pub manifest_path: PathBuf,
    pub models: Vec<ModelSpec>,
}

impl ModelCatalog {
    /// Reads `DIR/models.toml`. Files are not opened yet: hashes are checked when a model loads.
    pub fn load(dir: &Path) -> Result<Self> {
        let manifest_path = dir.join("models.toml");
        if !dir.is_dir() {
            return Err(Error::Manifest {
                path: dir.to_path_buf(),
                reason: "models directory does not exist (pass --models DIR or set SEMLOC_MODELS)".into(),
            });
        }
        let text = std::fs::read_to_string(&manifest_path).map_err(|e| Error::Manifest {
            path: manifest_path.clone(),
            reason: format!("{e} (a models directory needs a models.toml manifest)"),
        })?;
        let parsed: ManifestFile = toml::from_str(&text)
            .map_err(|e| Error::Manifest { path: manifest_path.clone(), reason: e.to_string() })?;
        let mut seen = std::collections::BTreeSet::new();
        for m in &parsed.model {
            if !seen.insert(m.name.clone()) {
                return Err(Error::Manifest {
                    path: manifest_path.clone(),
                    reason: format!("model name '{}' appears twice", m.name),
                });
            }
            if m.task == Task::SemanticSegmentation && m.labels.is_empty() {
                return Err(Error::Manifest {
                    path: manifest_path.clone(),
                    reason: format!("segmentation model '{}' needs a `labels` list", m.name),
                });
            }
            if let Some(bad) = m.dynamic.iter().find(|d| !m.labels.contains(d)) {
                return Err(Error::Manifest {
                    path: manifest_path.clone(),
                    reason: format!("model '{}': dynamic class '{bad}' is not among its labels", m.name),
                });
            }
        }
        Ok(ModelCatalog { dir: dir.to_path_buf(), manifest_path, models: parsed.model })
    }

    /// The models directory from a command-line flag, else from `SEMLOC_MODELS`, else none.
    pub fn resolve_dir(flag: Option<&Path>) -> Option<PathBuf> {
        flag.map(Path::to_path_buf)
            .or_else(|| std::env::var_os(MODELS_ENV).filter(|v| !v.is_empty()).map(PathBuf::from))
    }

    pub fn get(&self, name: &str) -> Option<&ModelSpec> {
        self.models.iter().find(|m| m.name == name)
    }

    /// The model of `task` named `name` (an error when there is none), or without a name
    /// the manifest's first model of that task (`None` when it has none).
    pub fn select(&self, task: Task, name: Option<&str>) -> Result<Option<&ModelSpec>> {
        match name {
            Some(n) => self.get(n).filter(|m| m.task == task).map(Some).ok_or_else(|| Error::Manifest {
                path: self.manifest_path.clone(),
                reason: format!("no {} model named '{n}'", task.as_str()),
            }),
            None => Ok(self.by_task(task).next()),
        }
    }

    pub fn by_task(&self, task: Task) -> impl Iterator<Item = &ModelSpec> {
        self.models.iter().filter(move |m| m.task == task)
    }

    pub fn path_of(&self, spec: &ModelSpec) -> PathBuf {
        self.dir.join(&spec.file)
    }
}
