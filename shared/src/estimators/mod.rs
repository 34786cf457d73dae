//! Geometric estimators for localization, in COLMAP's split of minimal solver, estimator
//! and RANSAC loop:
//!
//! - [`mod@p3p`]: the Lambda Twist P3P minimal solver (Persson and Nordberg, ECCV 2018);
//! - [`homography`]: the normalised DLT and the transfer error, and RANSAC homographies
//!   between two images (the inlier count `S_c` of the paper's SCW, Eq. 1);
//! - [`mod@ransac`]: the generic loop with adaptive stopping, a fixed seed (ChaCha8) and
//!   LO-RANSAC local optimisation, and the two scorings of the paper:
//!   - Eq. 5, the standard indicator `T(p, M) = 1` if `e_p < e_t`, else 0
//!     ([`Scoring::Inliers`]: inlier count, ties broken by the sum of squared errors);
//!   - Eq. 6, the weighted indicator `1 - (e_p / (mu_p e_t))^2` if `e_p < mu_p e_t`,
//!     else 0, with `mu_p` in (0, 1] the reduction ratio of correspondence `p` (the
//!     normalised SCW) ([`Scoring::Weighted`]; its inliers are the `e_p < mu_p e_t`);
//!     with `RansacOptions::weighted_sampling`, weighted mode also draws its minimal
//!     samples with probability proportional to `mu_p` (the paper's "bias sampling");
//! - [`pnp`]: absolute pose RANSAC from 2D-3D matches (P3P on bearings, reprojection error
//!   in pixels through the camera model, LM local optimisation and final refinement);
//! - [`refine`]: Levenberg-Marquardt pose refinement on pixel reprojection error;
//! - [`focal`]: the focal length search around PnP, for queries whose focal is unknown;
//! - [`similarity`]: a robust 7-DoF similarity between corresponding 3D points (a map's
//!   frame to a surveyed one).
//!
//! Everything is a pure function of its inputs (no I/O, deterministic for a seed).

// Negated comparisons such as `!(x > 0.0)` are deliberate here: they also reject NaN.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod focal;
pub mod homography;
pub mod p3p;
pub mod pnp;
pub mod ransac;
pub mod refine;
pub mod similarity;

#[cfg(test)]
pub(crate) mod synthetic;

pub use focal::{focal_search_ranges, search_distortion, search_focal};
pub use homography::{estimate_homography, estimate_homography_scored, homography_dlt, transfer_error_sq, HomographyEstimator};
pub use p3p::p3p;
pub use pnp::{estimate_absolute_pose, AbsolutePoseEstimator, PoseHypothesis};
pub use ransac::{evaluate_model, ransac, required_iterations, Estimator, RansacOptions, RansacReport, Scoring};
pub use similarity::{estimate_similarity, SimilarityEstimator};
pub use refine::{mean_reprojection_error, refine_pose, refine_pose_with, RefineOptions, RobustLoss};
