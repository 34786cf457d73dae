//! The pipeline stages of the semantic visual localization toolkit, after Fan et al.,
//! "Visual Localization Using Semantic Segmentation and Depth Prediction".
//!
//! Data flows one way. Images ([`image`], [`camera`]) go to networks ([`model_runtime`]):
//! local features ([`features`]), per-pixel labels ([`semantics`]), relative depth
//! ([`depth`]) and global descriptors ([`retrieval`]), whose outputs are kept in
//! [`network_cache`]; how far the segmentation and depth networks can be trusted on a
//! map's scene is measured by the map itself ([`network_calibration`]). Features go to matches ([`matching`]), matches to geometry
//! ([`geometry`], [`estimators`], COLMAP through [`sfm`] and [`colmap`]).
//!
//! Two pipelines are built from these stages:
//! - [`mapping`]: database images to one map bundle ([`bundle`]);
//! - [`localization`]: a query image against a bundle to a pose, through retrieval,
//!   SCW, SCC, pose clustering, weighted RANSAC and DCV.
//!
//! A map placed on the Earth ([`georeference`]) turns a photo's GPS fix into a position
//! prior for retrieval. [`evaluation`] measures poses and matches; [`viz`] draws what the checks kept, and
//! [`plan`] places a map and a pose on a view from above. The
//! binaries `mapper` and `localizer` parse arguments and call these.

pub mod error;
pub mod files;
pub mod blob;
#[cfg(feature = "cli")]
pub mod cli;
pub mod image;
pub mod camera;
pub mod georeference;
pub mod geometry;
pub mod model_runtime;
pub mod features;
pub mod semantics;
pub mod depth;
pub mod network_calibration;
pub mod retrieval;
pub mod network_cache;
pub mod matching;
pub mod estimators;
pub mod colmap;
pub mod sfm;
pub mod bundle;
pub mod mapping;
pub mod localization;
pub mod profile;
pub mod evaluation;
pub mod viz;
pub mod plan;

pub use error::{Error, Result};
