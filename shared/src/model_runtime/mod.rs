//! Model runtime: a models directory with a manifest, and ONNX Runtime sessions for the
//! four network tasks of the paper (local features, semantic segmentation, monocular
//! depth, global image descriptor).

mod manifest;
mod network;
mod session;

pub use manifest::{ModelCatalog, ModelRef, ModelSpec, Precision, QuantizationRecord, RewriteRecord, Task, MODELS_ENV};
pub use network::TaskNetwork;
pub use session::{find_onnxruntime_library, ort_threads, sha256_hex, ModelOutputs, OnnxModel, TensorInfo, ORT_LIB_ENV, ORT_THREADS_ENV};
