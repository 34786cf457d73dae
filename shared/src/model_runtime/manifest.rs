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
//! precision = "int8"            # float32 (default) | int8
//! derived_from = { name = "r2d2", sha256 = "c0e6..." }  # a variant: the float model it was made from
//! quantization = { method = "...", calibration = "...", float_nodes = [...], parity = { ... } }
//! rewrite = { method = "...", parity = { ... } }  # a variant that computes the same values faster
//! ```
//!
//! A variant (an entry with `derived_from`) is not chosen by name, and it describes images
//! in the descriptor space of the model it derives from, so maps built with one accept
//! queries run with the other. A quantized variant (`quantization`, written by
//! `scripts/quantize_models.py`) stands in for its model when a tool asks for its precision
//! (`--profile int8`); a rewrite (`rewrite`, written by `scripts/aliked_sparse_head.py`: the
//! same computation in another order, checked against its model) stands in for it always.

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

/// The arithmetic a model file computes in.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
pub enum Precision {
    #[default]
    Float32,
    Int8,
}

impl Precision {
    pub fn as_str(self) -> &'static str {
        match self {
            Precision::Float32 => "float32",
            Precision::Int8 => "int8",
        }
    }
}

/// One model file: its manifest name and sha256 (what a variant derives from, what a map records).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelRef {
    pub name: String,
    pub sha256: String,
}

/// How a quantized variant was made and how close it came to its float model (as the
/// quantization tool measured it; kept for people, not read by the pipeline).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct QuantizationRecord {
    pub method: String,
    pub calibration: String,
    /// Nodes left in float (heads whose outputs failed the parity check when quantized).
    pub float_nodes: Vec<String>,
    /// Parity figures against the float model (cosines, correlations, run times).
    pub parity: BTreeMap<String, f64>,
}

/// How a rewritten variant was made and how close it came to its model (as the rewriting
/// tool measured it; kept for people, not read by the pipeline).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RewriteRecord {
    pub method: String,
    /// Parity figures against the model it derives from (keypoints found, cosines, run times).
    pub parity: BTreeMap<String, f64>,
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
    #[serde(default)]
    pub precision: Precision,
    #[serde(default)]
    pub derived_from: Option<ModelRef>,
    #[serde(default)]
    pub quantization: Option<QuantizationRecord>,
    #[serde(default)]
    pub rewrite: Option<RewriteRecord>,
}

impl ModelSpec {
    /// The name the model is known by in maps: a variant's float model's.
    pub fn family_name(&self) -> &str {
        self.derived_from.as_ref().map_or(&self.name, |d| &d.name)
    }

    /// The sha256 of the float model a variant derives from, else the model's own: two
    /// models with the same lineage describe images in one descriptor space.
    pub fn lineage_sha256(&self) -> String {
        self.derived_from.as_ref().map_or(&self.sha256, |d| &d.sha256).trim().to_ascii_lowercase()
    }

    pub fn is_variant(&self) -> bool {
        self.derived_from.is_some()
    }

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
            if let Some(d) = &m.derived_from {
                let base = parsed.model.iter().find(|b| b.name == d.name && !b.is_variant());
                let fits = base.is_some_and(|b| b.sha256.trim().eq_ignore_ascii_case(d.sha256.trim()) && b.task == m.task);
                if !fits {
                    return Err(Error::Manifest {
                        path: manifest_path.clone(),
                        reason: format!(
                            "model '{}' derives from '{}' (sha256 {}), which this manifest {}; re-run {} on the current models",
                            m.name,
                            d.name,
                            d.sha256,
                            if base.is_some() { "has with another hash or task" } else { "does not list" },
                            if m.rewrite.is_some() { "scripts/aliked_sparse_head.py" } else { "scripts/quantize_models.py" }
                        ),
                    });
                }
            }
            if m.rewrite.is_some() && m.derived_from.is_none() {
                return Err(Error::Manifest {
                    path: manifest_path.clone(),
                    reason: format!("model '{}' is a rewrite (`rewrite`) of no model: it needs `derived_from`", m.name),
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
    /// the manifest's first model of that task (`None` when it has none); then its variant
    /// of `precision` when the manifest has one ([`Self::with_precision`]).
    pub fn select(&self, task: Task, name: Option<&str>, precision: Precision) -> Result<Option<&ModelSpec>> {
        let base = match name {
            Some(n) => self.get(n).filter(|m| m.task == task && !m.is_variant()).ok_or_else(|| Error::Manifest {
                path: self.manifest_path.clone(),
                reason: match self.get(n).and_then(|m| m.derived_from.as_ref()) {
                    Some(d) => format!("'{n}' is a {} variant of '{}': name '{}' and choose the precision (--profile)", self.get(n).map_or("", |m| m.precision.as_str()), d.name, d.name),
                    None => format!("no {} model named '{n}'", task.as_str()),
                },
            })?,
            None => match self.by_task(task).next() {
                Some(m) => m,
                None => return Ok(None),
            },
        };
        Ok(Some(self.with_precision(base, precision)))
    }

    /// The manifest's variant of `base` in `precision` (derived from that very file): its
    /// rewrite when `base` has that precision and the manifest has one, else its quantized
    /// variant; `base` itself when the manifest has no such variant. The caller tells them
    /// apart by the returned spec's `precision`.
    pub fn with_precision<'a>(&'a self, base: &'a ModelSpec, precision: Precision) -> &'a ModelSpec {
        let derives = |m: &ModelSpec| m.derived_from.as_ref().is_some_and(|d| d.name == base.name && d.sha256.trim().eq_ignore_ascii_case(base.sha256.trim()));
        let same = base.precision == precision;
        self.models.iter().find(|m| m.precision == precision && derives(m) && (m.rewrite.is_some() || !same)).unwrap_or(base)
    }

    /// The models of `task` a tool can name (variants stand in for them, see [`Self::with_precision`]).
    pub fn by_task(&self, task: Task) -> impl Iterator<Item = &ModelSpec> {
        self.models.iter().filter(move |m| m.task == task && !m.is_variant())
    }

    pub fn path_of(&self, spec: &ModelSpec) -> PathBuf {
        self.dir.join(&spec.file)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const FLOAT: &str = r#"
[[model]]
name = "r2d2"
file = "r2d2.onnx"
sha256 = "AA11"
task = "local_features"

[[model]]
name = "espnet"
file = "espnet.onnx"
sha256 = "bb22"
task = "semantic_segmentation"
labels = ["road", "car"]
"#;

    fn catalog(text: &str) -> Result<ModelCatalog> {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("models.toml"), text).unwrap();
        ModelCatalog::load(dir.path())
    }

    fn variant(derived_sha: &str) -> String {
        format!(
            "{FLOAT}\n[[model]]\nname = \"r2d2-int8\"\nfile = \"r2d2.int8.onnx\"\nsha256 = \"cc33\"\ntask = \"local_features\"\nprecision = \"int8\"\nderived_from = {{ name = \"r2d2\", sha256 = \"{derived_sha}\" }}\nquantization = {{ method = \"qdq\", float_nodes = [\"/clf/Conv\"], parity = {{ descriptors_cosine_median = 0.998 }} }}\n"
        )
    }

    #[test]
    fn a_variant_stands_in_for_its_float_model_only_when_its_precision_is_asked_for() {
        let c = catalog(&variant("aa11")).unwrap();
        let base = c.get("r2d2").unwrap();
        let int8 = c.with_precision(base, Precision::Int8);
        assert_eq!((int8.name.as_str(), int8.precision), ("r2d2-int8", Precision::Int8));
        assert_eq!((int8.family_name(), int8.lineage_sha256()), ("r2d2", "aa11".to_string()), "the variant belongs to the float model");
        assert_eq!(c.with_precision(base, Precision::Float32).name, "r2d2");
        // Without a variant, the float model is what there is; the caller sees its precision.
        let espnet = c.get("espnet").unwrap();
        assert_eq!(c.with_precision(espnet, Precision::Int8).precision, Precision::Float32);
        // Variants are not among the models a tool names, nor chosen by default.
        let names: Vec<&str> = c.by_task(Task::LocalFeatures).map(|m| m.name.as_str()).collect();
        assert_eq!(names, ["r2d2"]);
        assert_eq!(c.select(Task::LocalFeatures, None, Precision::Int8).unwrap().unwrap().name, "r2d2-int8");
        let err = c.select(Task::LocalFeatures, Some("r2d2-int8"), Precision::Float32).unwrap_err().to_string();
        assert!(err.contains("variant of 'r2d2'"), "{err}");
    }

    #[test]
    fn a_rewrite_stands_in_for_its_model_at_its_precision() {
        let text = format!("{}\n[[model]]\nname = \"r2d2-sparse\"\nfile = \"r2d2.sparse.onnx\"\nsha256 = \"dd44\"\ntask = \"local_features\"\nderived_from = {{ name = \"r2d2\", sha256 = \"aa11\" }}\nrewrite = {{ method = \"reordered\", parity = {{ cosine_min = 0.99999 }} }}\n", variant("aa11"));
        let c = catalog(&text).unwrap();
        let base = c.get("r2d2").unwrap();
        let float = c.with_precision(base, Precision::Float32);
        assert_eq!((float.name.as_str(), float.family_name(), float.lineage_sha256()), ("r2d2-sparse", "r2d2", "aa11".to_string()));
        assert_eq!(c.with_precision(base, Precision::Int8).name, "r2d2-int8", "the quantized variant still answers for int8");
        assert_eq!(c.select(Task::LocalFeatures, Some("r2d2"), Precision::Float32).unwrap().unwrap().name, "r2d2-sparse");
        let names: Vec<&str> = c.by_task(Task::LocalFeatures).map(|m| m.name.as_str()).collect();
        assert_eq!(names, ["r2d2"], "a rewrite is not named either");
        let orphan = text.replace("derived_from = { name = \"r2d2\", sha256 = \"aa11\" }\nrewrite", "rewrite");
        assert!(catalog(&orphan).unwrap_err().to_string().contains("needs `derived_from`"));
    }

    #[test]
    fn a_variant_of_another_file_is_refused_when_the_manifest_loads() {
        let err = catalog(&variant("ffff")).unwrap_err().to_string();
        assert!(err.contains("derives from 'r2d2'") && err.contains("quantize_models.py"), "{err}");
        let orphan = variant("aa11").replace("name = \"r2d2\", sha256", "name = \"superpoint\", sha256");
        assert!(catalog(&orphan).unwrap_err().to_string().contains("does not list"));
    }
}
