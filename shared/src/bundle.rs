//! The map bundle: one SQLite file holding everything the localizer needs.
//!
//! Schema (version [`SCHEMA_VERSION`]); blobs are little-endian arrays.
//!
//! | table | columns |
//! |---|---|
//! | `metadata` | `key` TEXT PRIMARY KEY, `value` TEXT: `schema_version`, `tool_version`, `created_at` (RFC 3339, UTC), `config` (JSON), `models` (JSON list of {name, task, sha256}), `global_descriptor_kind` |
//! | `labels` | `label_id` INTEGER PRIMARY KEY, `name`, `dynamic` (0/1): the segmentation model's classes |
//! | `cameras` | `camera_id` INTEGER PRIMARY KEY, `model` (COLMAP name), `width`, `height`, `params` (f64 blob, COLMAP order and pixel convention) |
//! | `extractors` | `extractor_id` INTEGER PRIMARY KEY, `name`, `dim`, `fingerprint` (model sha256 and settings) |
//! | `images` | `image_id` INTEGER PRIMARY KEY, `name` (relative to the image folder), `camera_id`, `registered` (0/1), `qw qx qy qz tx ty tz` (world-to-camera; NULL when not registered), `content_sha256`, `intrinsics_source` (file/exif/default) |
//! | `keypoints` | (`image_id`, `extractor_id`) PRIMARY KEY, `count`, `xy` (f32 x,y pairs, toolkit pixel convention: centre of the top-left pixel at 0,0), `scale` (f32), `scores` (f32 triples: score, reliability, repeatability), `labels` (u8, 255 = none), `point_ids` (i64, -1 = not in a 3D point) |
//! | `descriptors` | (`image_id`, `extractor_id`) PRIMARY KEY, `dim`, `data` (f16 rows) |
//! | `points3d` | `point_id` INTEGER PRIMARY KEY, `x y z`, `r g b`, `reprojection_error` (px), `label` (majority over the track, 255 = none), `vote_share` (fraction of the track with that label), `num_observations` |
//! | `observations` | `point_id`, `image_id`, `extractor_id`, `keypoint_index`: the 2D-3D relations of SfM |
//! | `global_descriptors` | `image_id` INTEGER PRIMARY KEY, `data` (f32 blob, L2-normalised) |
//! | `codebook` | `kind` TEXT PRIMARY KEY, `rows`, `dim`, `extractor` , `data` (f32 blob): the VLAD centroids |
//!
//! Bundles are written to a temporary file beside the target and renamed into place when
//! complete, so an interrupted write never leaves a partial bundle or damages an old one.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use nalgebra::Vector3;
use rusqlite::{params, Connection, OpenFlags};
use serde::{Deserialize, Serialize};

use crate::camera::{Camera, CameraModel, IntrinsicsSource};
use crate::features::{FeatureSet, Keypoint};
use crate::geometry::Pose;
use crate::semantics::LabelSet;
use crate::{Error, Result};

pub const SCHEMA_VERSION: u32 = 1;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelRecord {
    pub name: String,
    pub task: String,
    pub sha256: String,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ExtractorRecord {
    pub name: String,
    pub dim: usize,
    pub fingerprint: String,
}

/// One extractor's keypoints on one map image, with their labels and 3D points.
#[derive(Clone, Debug, PartialEq)]
pub struct ImageFeatures {
    pub features: FeatureSet,
    pub labels: Vec<u8>,
    /// Index into [`MapBundle::points`] per keypoint, -1 when none.
    pub point_ids: Vec<i64>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct MapImage {
    pub name: String,
    pub camera_id: u32,
    pub pose: Option<Pose>,
    pub content_sha256: String,
    pub intrinsics_source: IntrinsicsSource,
    /// One entry per extractor, in the order of [`MapBundle::extractors`].
    pub features: Vec<ImageFeatures>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct MapPoint {
    pub xyz: Vector3<f64>,
    pub rgb: [u8; 3],
    pub reprojection_error: f64,
    pub label: u8,
    pub vote_share: f32,
    pub num_observations: u32,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Observation {
    pub point_id: u32,
    pub image: u32,
    pub extractor: u32,
    pub keypoint: u32,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Codebook {
    pub kind: String,
    pub extractor: String,
    pub dim: usize,
    pub centroids: Vec<f32>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct MapBundle {
    pub tool_version: String,
    pub created_at: String,
    pub config: serde_json::Value,
    pub models: Vec<ModelRecord>,
    pub labels: LabelSet,
    pub cameras: BTreeMap<u32, Camera>,
    pub extractors: Vec<ExtractorRecord>,
    /// Image ids are indices into this list.
    pub images: Vec<MapImage>,
    /// Point ids are indices into this list.
    pub points: Vec<MapPoint>,
    pub observations: Vec<Observation>,
    pub global_descriptor_kind: String,
    pub global_descriptor_dim: usize,
    /// One row per image (empty for images without one).
    pub global_descriptors: Vec<Vec<f32>>,
    pub codebook: Option<Codebook>,
}

fn sql_err(path: &Path) -> impl Fn(rusqlite::Error) -> Error + '_ {
    move |e| Error::Invalid(format!("map bundle {}: {e}", path.display()))
}

fn f32_blob(v: impl IntoIterator<Item = f32>) -> Vec<u8> {
    v.into_iter().flat_map(f32::to_le_bytes).collect()
}

fn f64_blob(v: &[f64]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn f16_blob(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|&x| half::f16::from_f32(x).to_le_bytes()).collect()
}

fn from_blob<const N: usize, T>(b: &[u8], f: fn([u8; N]) -> T) -> Vec<T> {
    b.chunks_exact(N).map(|c| f(c.try_into().expect("chunk of N bytes"))).collect()
}

const SCHEMA: &str = "
CREATE TABLE metadata (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE labels (label_id INTEGER PRIMARY KEY, name TEXT NOT NULL, dynamic INTEGER NOT NULL);
CREATE TABLE cameras (camera_id INTEGER PRIMARY KEY, model TEXT NOT NULL, width INTEGER NOT NULL, height INTEGER NOT NULL, params BLOB NOT NULL);
CREATE TABLE extractors (extractor_id INTEGER PRIMARY KEY, name TEXT NOT NULL UNIQUE, dim INTEGER NOT NULL, fingerprint TEXT NOT NULL);
CREATE TABLE images (image_id INTEGER PRIMARY KEY, name TEXT NOT NULL UNIQUE, camera_id INTEGER NOT NULL REFERENCES cameras,
    registered INTEGER NOT NULL, qw REAL, qx REAL, qy REAL, qz REAL, tx REAL, ty REAL, tz REAL,
    content_sha256 TEXT NOT NULL, intrinsics_source TEXT NOT NULL);
CREATE TABLE keypoints (image_id INTEGER NOT NULL REFERENCES images, extractor_id INTEGER NOT NULL REFERENCES extractors,
    count INTEGER NOT NULL, xy BLOB NOT NULL, scale BLOB NOT NULL, scores BLOB NOT NULL, labels BLOB NOT NULL, point_ids BLOB NOT NULL,
    PRIMARY KEY (image_id, extractor_id));
CREATE TABLE descriptors (image_id INTEGER NOT NULL, extractor_id INTEGER NOT NULL, dim INTEGER NOT NULL, data BLOB NOT NULL,
    PRIMARY KEY (image_id, extractor_id));
CREATE TABLE points3d (point_id INTEGER PRIMARY KEY, x REAL NOT NULL, y REAL NOT NULL, z REAL NOT NULL,
    r INTEGER NOT NULL, g INTEGER NOT NULL, b INTEGER NOT NULL, reprojection_error REAL NOT NULL,
    label INTEGER NOT NULL, vote_share REAL NOT NULL, num_observations INTEGER NOT NULL);
CREATE TABLE observations (point_id INTEGER NOT NULL, image_id INTEGER NOT NULL, extractor_id INTEGER NOT NULL, keypoint_index INTEGER NOT NULL);
CREATE TABLE global_descriptors (image_id INTEGER PRIMARY KEY, data BLOB NOT NULL);
CREATE TABLE codebook (kind TEXT PRIMARY KEY, extractor TEXT NOT NULL, rows INTEGER NOT NULL, dim INTEGER NOT NULL, data BLOB NOT NULL);
";

/// A temporary path beside `target`, so that the final rename stays on one file system.
pub fn temporary_path_for(target: &Path) -> PathBuf {
    let name = target.file_name().and_then(|n| n.to_str()).unwrap_or("bundle");
    target.with_file_name(format!(".{name}.partial-{}", std::process::id()))
}

impl MapBundle {
    /// The scene scale: median distance from a registered camera to the 3D points it
    /// observes (sampled over at most ~20,000 observations). 1 for an empty map.
    pub fn scene_scale(&self) -> f64 {
        let mut distances: Vec<f64> = self
            .observations
            .iter()
            .step_by((self.observations.len() / 20_000).max(1))
            .filter_map(|o| {
                let pose = self.images.get(o.image as usize)?.pose?;
                Some((self.points.get(o.point_id as usize)?.xyz - pose.center()).norm())
            })
            .collect();
        distances.sort_by(f64::total_cmp);
        distances.get(distances.len() / 2).copied().unwrap_or(1.0).max(1e-9)
    }

    /// Writes the bundle to a temporary file and renames it to `path` when complete.
    pub fn write(&self, path: &Path) -> Result<()> {
        let tmp = temporary_path_for(path);
        let _ = std::fs::remove_file(&tmp);
        let result = self.write_to(&tmp).and_then(|_| std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e)));
        if result.is_err() {
            let _ = std::fs::remove_file(&tmp);
        }
        result
    }

    fn write_to(&self, path: &Path) -> Result<()> {
        let e = sql_err(path);
        let mut db = Connection::open(path).map_err(&e)?;
        db.execute_batch("PRAGMA journal_mode = OFF; PRAGMA synchronous = OFF;").map_err(&e)?;
        let tx = db.transaction().map_err(&e)?;
        tx.execute_batch(SCHEMA).map_err(&e)?;
        let meta = [
            ("schema_version", SCHEMA_VERSION.to_string()),
            ("tool_version", self.tool_version.clone()),
            ("created_at", self.created_at.clone()),
            ("config", self.config.to_string()),
            ("models", serde_json::to_string(&self.models).unwrap_or_default()),
            ("global_descriptor_kind", self.global_descriptor_kind.clone()),
        ];
        for (k, v) in meta {
            tx.execute("INSERT INTO metadata VALUES (?1, ?2)", params![k, v]).map_err(&e)?;
        }
        for (i, name) in self.labels.names.iter().enumerate() {
            tx.execute("INSERT INTO labels VALUES (?1, ?2, ?3)", params![i as i64, name, self.labels.dynamic[i] as i64]).map_err(&e)?;
        }
        for (id, c) in &self.cameras {
            tx.execute("INSERT INTO cameras VALUES (?1, ?2, ?3, ?4, ?5)", params![id, c.model.name(), c.width, c.height, f64_blob(&c.params)])
                .map_err(&e)?;
        }
        for (i, x) in self.extractors.iter().enumerate() {
            tx.execute("INSERT INTO extractors VALUES (?1, ?2, ?3, ?4)", params![i as i64, x.name, x.dim as i64, x.fingerprint]).map_err(&e)?;
        }
        {
            let mut ins_img = tx.prepare("INSERT INTO images VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12, ?13)").map_err(&e)?;
            let mut ins_kp = tx.prepare("INSERT INTO keypoints VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8)").map_err(&e)?;
            let mut ins_desc = tx.prepare("INSERT INTO descriptors VALUES (?1, ?2, ?3, ?4)").map_err(&e)?;
            for (id, im) in self.images.iter().enumerate() {
                let (q, t) = match &im.pose {
                    Some(p) => (p.qvec().map(Some), p.tvec().map(Some)),
                    None => ([None; 4], [None; 3]),
                };
                let source = serde_json::to_value(im.intrinsics_source).ok().and_then(|v| v.as_str().map(str::to_string)).unwrap_or_default();
                ins_img
                    .execute(params![id as i64, im.name, im.camera_id, im.pose.is_some() as i64, q[0], q[1], q[2], q[3], t[0], t[1], t[2], im.content_sha256, source])
                    .map_err(&e)?;
                for (x, f) in im.features.iter().enumerate() {
                    let k = &f.features.keypoints;
                    ins_kp
                        .execute(params![
                            id as i64,
                            x as i64,
                            k.len() as i64,
                            f32_blob(k.iter().flat_map(|p| [p.x, p.y])),
                            f32_blob(k.iter().map(|p| p.scale)),
                            f32_blob(k.iter().flat_map(|p| [p.score, p.reliability, p.repeatability])),
                            f.labels.clone(),
                            f.point_ids.iter().flat_map(|p| p.to_le_bytes()).collect::<Vec<u8>>(),
                        ])
                        .map_err(&e)?;
                    ins_desc.execute(params![id as i64, x as i64, f.features.dim as i64, f16_blob(&f.features.descriptors)]).map_err(&e)?;
                }
            }
            let mut ins_pt = tx.prepare("INSERT INTO points3d VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11)").map_err(&e)?;
            for (id, p) in self.points.iter().enumerate() {
                ins_pt
                    .execute(params![id as i64, p.xyz.x, p.xyz.y, p.xyz.z, p.rgb[0], p.rgb[1], p.rgb[2], p.reprojection_error, p.label, p.vote_share, p.num_observations])
                    .map_err(&e)?;
            }
            let mut ins_obs = tx.prepare("INSERT INTO observations VALUES (?1, ?2, ?3, ?4)").map_err(&e)?;
            for o in &self.observations {
                ins_obs.execute(params![o.point_id, o.image, o.extractor, o.keypoint]).map_err(&e)?;
            }
            let mut ins_g = tx.prepare("INSERT INTO global_descriptors VALUES (?1, ?2)").map_err(&e)?;
            for (id, g) in self.global_descriptors.iter().enumerate() {
                if !g.is_empty() {
                    ins_g.execute(params![id as i64, f32_blob(g.iter().copied())]).map_err(&e)?;
                }
            }
        }
        if let Some(c) = &self.codebook {
            tx.execute(
                "INSERT INTO codebook VALUES (?1, ?2, ?3, ?4, ?5)",
                params![c.kind, c.extractor, (c.centroids.len() / c.dim.max(1)) as i64, c.dim as i64, f32_blob(c.centroids.iter().copied())],
            )
            .map_err(&e)?;
        }
        tx.commit().map_err(&e)?;
        Ok(())
    }

    /// Opens a bundle, checking that it is one and of this schema version.
    pub fn open(path: &Path) -> Result<Self> {
        if !path.is_file() {
            return Err(Error::Invalid(format!("map bundle {} does not exist (build one with `mapper build`)", path.display())));
        }
        let e = sql_err(path);
        let db = Connection::open_with_flags(path, OpenFlags::SQLITE_OPEN_READ_ONLY).map_err(&e)?;
        let not_bundle = |why: String| Error::Invalid(format!("{} is not a readable map bundle: {why}", path.display()));
        let meta: BTreeMap<String, String> = db
            .prepare("SELECT key, value FROM metadata")
            .and_then(|mut s| s.query_map([], |r| Ok((r.get(0)?, r.get(1)?)))?.collect())
            .map_err(|err| not_bundle(err.to_string()))?;
        let version: u32 = meta.get("schema_version").and_then(|v| v.parse().ok()).ok_or_else(|| not_bundle("no schema_version".into()))?;
        if version != SCHEMA_VERSION {
            return Err(Error::Invalid(format!(
                "map bundle {} has schema version {version}, but this tool reads version {SCHEMA_VERSION}; rebuild it with this version's `mapper build`",
                path.display()
            )));
        }
        let check: String = db.query_row("PRAGMA quick_check", [], |r| r.get(0)).map_err(|err| not_bundle(err.to_string()))?;
        if check != "ok" {
            return Err(not_bundle(format!("integrity check failed ({check}); the file is truncated or damaged")));
        }
        Self::read_tables(&db, meta).map_err(|err| not_bundle(err.to_string()))
    }

    fn read_tables(db: &Connection, meta: BTreeMap<String, String>) -> rusqlite::Result<Self> {
        let mut labels = LabelSet::default();
        for row in db.prepare("SELECT name, dynamic FROM labels ORDER BY label_id")?.query_map([], |r| Ok((r.get::<_, String>(0)?, r.get::<_, i64>(1)?)))? {
            let (n, d) = row?;
            labels.names.push(n);
            labels.dynamic.push(d != 0);
        }
        let mut cameras = BTreeMap::new();
        let mut s = db.prepare("SELECT camera_id, model, width, height, params FROM cameras")?;
        for row in s.query_map([], |r| Ok((r.get::<_, u32>(0)?, r.get::<_, String>(1)?, r.get::<_, u32>(2)?, r.get::<_, u32>(3)?, r.get::<_, Vec<u8>>(4)?)))? {
            let (id, model, w, h, p) = row?;
            let model = CameraModel::from_name(&model).ok_or(rusqlite::Error::InvalidColumnType(1, model, rusqlite::types::Type::Text))?;
            cameras.insert(id, Camera { model, width: w, height: h, params: from_blob(&p, f64::from_le_bytes) });
        }
        let extractors: Vec<ExtractorRecord> = db
            .prepare("SELECT name, dim, fingerprint FROM extractors ORDER BY extractor_id")?
            .query_map([], |r| Ok(ExtractorRecord { name: r.get(0)?, dim: r.get::<_, i64>(1)? as usize, fingerprint: r.get(2)? }))?
            .collect::<rusqlite::Result<_>>()?;
        let mut images = Vec::new();
        let mut s = db.prepare("SELECT name, camera_id, registered, qw, qx, qy, qz, tx, ty, tz, content_sha256, intrinsics_source FROM images ORDER BY image_id")?;
        let rows = s.query_map([], |r| {
            let registered: i64 = r.get(2)?;
            let pose = if registered != 0 {
                let g = |i: usize| r.get::<_, f64>(i);
                Some(Pose::from_qt([g(3)?, g(4)?, g(5)?, g(6)?], [g(7)?, g(8)?, g(9)?]))
            } else {
                None
            };
            let source: String = r.get(11)?;
            Ok(MapImage {
                name: r.get(0)?,
                camera_id: r.get(1)?,
                pose,
                content_sha256: r.get(10)?,
                intrinsics_source: serde_json::from_value(serde_json::Value::String(source)).unwrap_or(IntrinsicsSource::Default),
                features: Vec::new(),
            })
        })?;
        for im in rows {
            images.push(im?);
        }
        let mut s = db.prepare(
            "SELECT k.image_id, k.extractor_id, k.count, k.xy, k.scale, k.scores, k.labels, k.point_ids, d.dim, d.data
             FROM keypoints k JOIN descriptors d ON k.image_id = d.image_id AND k.extractor_id = d.extractor_id
             ORDER BY k.image_id, k.extractor_id",
        )?;
        let rows = s.query_map([], |r| {
            Ok((
                r.get::<_, i64>(0)? as usize,
                r.get::<_, i64>(1)? as usize,
                r.get::<_, i64>(2)? as usize,
                r.get::<_, Vec<u8>>(3)?,
                r.get::<_, Vec<u8>>(4)?,
                r.get::<_, Vec<u8>>(5)?,
                r.get::<_, Vec<u8>>(6)?,
                r.get::<_, Vec<u8>>(7)?,
                r.get::<_, i64>(8)? as usize,
                r.get::<_, Vec<u8>>(9)?,
            ))
        })?;
        for row in rows {
            let (img, ex, n, xy, scale, scores, labels, point_ids, dim, data) = row?;
            let xy = from_blob(&xy, f32::from_le_bytes);
            let scale = from_blob(&scale, f32::from_le_bytes);
            let scores = from_blob(&scores, f32::from_le_bytes);
            let point_ids = from_blob(&point_ids, i64::from_le_bytes);
            let descriptors: Vec<f32> = from_blob(&data, |b: [u8; 2]| half::f16::from_le_bytes(b).to_f32());
            let consistent = xy.len() == 2 * n && scale.len() == n && scores.len() == 3 * n && labels.len() == n && point_ids.len() == n && descriptors.len() == n * dim;
            let name = extractors.get(ex).map(|x| x.name.clone());
            let (Some(image), Some(name), true) = (images.get_mut(img), name, consistent) else {
                return Err(rusqlite::Error::InvalidQuery);
            };
            let keypoints = (0..n)
                .map(|i| Keypoint { x: xy[2 * i], y: xy[2 * i + 1], scale: scale[i], score: scores[3 * i], reliability: scores[3 * i + 1], repeatability: scores[3 * i + 2] })
                .collect();
            if image.features.len() != ex {
                return Err(rusqlite::Error::InvalidQuery);
            }
            image.features.push(ImageFeatures { features: FeatureSet { extractor: name, dim, keypoints, descriptors }, labels, point_ids });
        }
        let points: Vec<MapPoint> = db
            .prepare("SELECT x, y, z, r, g, b, reprojection_error, label, vote_share, num_observations FROM points3d ORDER BY point_id")?
            .query_map([], |r| {
                Ok(MapPoint {
                    xyz: Vector3::new(r.get(0)?, r.get(1)?, r.get(2)?),
                    rgb: [r.get(3)?, r.get(4)?, r.get(5)?],
                    reprojection_error: r.get(6)?,
                    label: r.get(7)?,
                    vote_share: r.get::<_, f64>(8)? as f32,
                    num_observations: r.get(9)?,
                })
            })?
            .collect::<rusqlite::Result<_>>()?;
        let observations: Vec<Observation> = db
            .prepare("SELECT point_id, image_id, extractor_id, keypoint_index FROM observations")?
            .query_map([], |r| Ok(Observation { point_id: r.get(0)?, image: r.get(1)?, extractor: r.get(2)?, keypoint: r.get(3)? }))?
            .collect::<rusqlite::Result<_>>()?;
        let mut global_descriptors = vec![Vec::new(); images.len()];
        for row in db.prepare("SELECT image_id, data FROM global_descriptors")?.query_map([], |r| Ok((r.get::<_, i64>(0)? as usize, r.get::<_, Vec<u8>>(1)?)))? {
            let (id, data) = row?;
            if let Some(slot) = global_descriptors.get_mut(id) {
                *slot = from_blob(&data, f32::from_le_bytes);
            }
        }
        let global_descriptor_dim = global_descriptors.iter().map(Vec::len).max().unwrap_or(0);
        let codebook = db
            .prepare("SELECT kind, extractor, dim, data FROM codebook")?
            .query_map([], |r| {
                Ok(Codebook { kind: r.get(0)?, extractor: r.get(1)?, dim: r.get::<_, i64>(2)? as usize, centroids: from_blob(&r.get::<_, Vec<u8>>(3)?, f32::from_le_bytes) })
            })?
            .next()
            .transpose()?;
        Ok(MapBundle {
            tool_version: meta.get("tool_version").cloned().unwrap_or_default(),
            created_at: meta.get("created_at").cloned().unwrap_or_default(),
            config: meta.get("config").and_then(|c| serde_json::from_str(c).ok()).unwrap_or(serde_json::Value::Null),
            models: meta.get("models").and_then(|c| serde_json::from_str(c).ok()).unwrap_or_default(),
            labels,
            cameras,
            extractors,
            images,
            points,
            observations,
            global_descriptor_kind: meta.get("global_descriptor_kind").cloned().unwrap_or_default(),
            global_descriptor_dim,
            global_descriptors,
            codebook,
        })
    }
}
