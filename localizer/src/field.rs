//! The field page of `localizer serve`: one self-contained HTML page (`GET /`, no build
//! step and no external assets, for a crew on an offline site network) and the plan view
//! of the map it draws the answers on (`GET /map/overview`), computed once at start.

use anyhow::{Context, Result};
use serde::Serialize;

use shared::bundle::MapCatalog;
use shared::evaluation::quantile;
use shared::geometry::Pose;
use shared::localization::MapIndex;
use shared::plan::{PlanFrame, UpSource};
use shared::sfm::SfmMode;

/// The page, served as is.
pub const PAGE: &str = include_str!("field_page.html");

/// At most this many 3D points are drawn: enough to see the streets and walls, few
/// enough for a phone to draw at once.
const OVERVIEW_POINTS: usize = 20_000;

/// The map seen from above, in plan coordinates (metres of the map along its
/// `right` and `forward` axes).
#[derive(Serialize)]
pub struct MapOverview {
    pub map: String,
    /// The world's up direction the plan looks down along, and where it came from.
    pub up: [f64; 3],
    pub up_source: UpSource,
    pub right: [f64; 3],
    pub forward: [f64; 3],
    /// The extent to draw: `[min_x, min_y, max_x, max_y]`, the middle 98 % of the points
    /// and every camera, padded.
    pub bounds: [f64; 4],
    pub labels: Vec<LabelEntry>,
    /// `[x, y, label]` per drawn point.
    pub points: Vec<(f32, f32, u8)>,
    pub points_in_map: usize,
    pub cameras: Vec<PlanCamera>,
    /// The frame, to place the answers on the same plan.
    #[serde(skip)]
    pub frame: PlanFrame,
}

#[derive(Serialize)]
pub struct LabelEntry {
    pub id: u8,
    pub name: String,
    /// `#rrggbb`.
    pub colour: String,
    pub dynamic: bool,
    /// Drawn points with this label.
    pub points: usize,
}

/// A camera on the plan: where it stands and which way it looks.
#[derive(Clone, Debug, Serialize)]
pub struct PlanCamera {
    pub name: String,
    pub x: f64,
    pub y: f64,
    /// Degrees counter-clockwise from the plan's right axis; `None` when it looks straight
    /// up or down.
    pub heading_deg: Option<f64>,
}

/// Whether the map's coordinates are a survey's: its poses were given (`mapper build
/// --poses`), or it was aligned to surveyed cameras or points (`mapper align`).
fn surveyed(catalog: &MapCatalog) -> bool {
    catalog.config.sfm_mode == SfmMode::Triangulate || catalog.lineage.iter().any(|step| step.alignment.is_some())
}

fn hex(c: [u8; 3]) -> String {
    format!("#{:02x}{:02x}{:02x}", c[0], c[1], c[2])
}

impl MapOverview {
    pub fn compute(map: &MapIndex, name: &str) -> Result<MapOverview> {
        let catalog = &map.catalog;
        let frame = PlanFrame::of_cameras(catalog.images.iter().filter_map(|im| im.pose.as_ref()), surveyed(catalog));
        let cameras: Vec<PlanCamera> = catalog.images.iter().filter_map(|im| Some(plan_camera(&frame, &im.name, im.pose.as_ref()?))).collect();
        let sample = map.features.sample_points(OVERVIEW_POINTS).context("cannot read the map's points for its plan view")?;
        let points: Vec<(f32, f32, u8)> = sample
            .iter()
            .map(|p| {
                let [x, y] = frame.project(&p.xyz);
                (x as f32, y as f32, p.label)
            })
            .collect();
        let mut labels: Vec<LabelEntry> = catalog
            .labels
            .names
            .iter()
            .enumerate()
            .map(|(id, label)| LabelEntry { id: id as u8, name: label.clone(), colour: hex(catalog.labels.colour(id as u8)), dynamic: catalog.labels.is_dynamic(id as u8), points: 0 })
            .collect();
        labels.push(LabelEntry { id: shared::semantics::UNLABELED, name: "unlabeled".into(), colour: hex(catalog.labels.colour(shared::semantics::UNLABELED)), dynamic: false, points: 0 });
        for &(_, _, label) in &points {
            if let Some(entry) = labels.iter_mut().find(|l| l.id == label) {
                entry.points += 1;
            }
        }
        let bounds = extent(&points, &cameras);
        Ok(MapOverview {
            map: name.to_string(),
            up: frame.up.into(),
            up_source: frame.up_source,
            right: frame.right.into(),
            forward: frame.forward.into(),
            bounds,
            labels,
            points_in_map: map.table_rows.get("points3d").copied().unwrap_or(0),
            points,
            cameras,
            frame,
        })
    }
}

/// A camera's place and heading on the plan.
pub fn plan_camera(frame: &PlanFrame, name: &str, pose: &Pose) -> PlanCamera {
    let ([x, y], heading_deg) = frame.camera(pose);
    PlanCamera { name: name.to_string(), x, y, heading_deg }
}

/// The middle 98 % of the points on each axis, with every camera, padded by 5 %: a few
/// stray points far away (SfM leaves some) must not shrink the map to a dot.
fn extent(points: &[(f32, f32, u8)], cameras: &[PlanCamera]) -> [f64; 4] {
    let axis = |of_point: &dyn Fn(&(f32, f32, u8)) -> f64, of_camera: &dyn Fn(&PlanCamera) -> f64| {
        let mut v: Vec<f64> = points.iter().map(of_point).collect();
        v.sort_by(f64::total_cmp);
        let (mut lo, mut hi) = (quantile(&v, 0.01).unwrap_or(f64::INFINITY), quantile(&v, 0.99).unwrap_or(f64::NEG_INFINITY));
        for c in cameras {
            lo = lo.min(of_camera(c));
            hi = hi.max(of_camera(c));
        }
        if !lo.is_finite() || !hi.is_finite() {
            (lo, hi) = (-1.0, 1.0);
        }
        (lo, hi)
    };
    let (x0, x1) = axis(&|p| p.0 as f64, &|c| c.x);
    let (y0, y1) = axis(&|p| p.1 as f64, &|c| c.y);
    let pad = 0.05 * (x1 - x0).max(y1 - y0).max(1e-3);
    [x0 - pad, y0 - pad, x1 + pad, y1 + pad]
}
