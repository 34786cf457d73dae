//! The pipeline stages of the semantic visual localization toolkit, after Fan et al.,
//! "Visual Localization Using Semantic Segmentation and Depth Prediction".
//!
//! Data flows one way: images ([`image`]) to networks ([`model_runtime`]) to local
//! features ([`features`]), per-pixel labels ([`semantics`]), relative depth ([`depth`])
//! and global descriptors ([`retrieval`]); features to matches ([`matching`]).
//! The binaries `mapper` and `localizer` wire these stages together.

pub mod error;
pub mod files;
pub mod camera;
pub mod colmap;
pub mod geometry;
pub mod estimators;
pub mod image;
pub mod evaluation;
pub mod model_runtime;
pub mod features;
pub mod matching;
pub mod semantics;
pub mod depth;
pub mod retrieval;
pub mod bundle;
pub mod localization;
pub mod plot;
pub mod sfm;
pub mod viz;

pub use error::{Error, Result};
