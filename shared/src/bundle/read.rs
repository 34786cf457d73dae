//! Reading a bundle, table by table. Every row is checked as it is read (ids in
//! sequence, blob lengths, values in range); [`super::validate`] then checks what rows
//! of different tables say about each other. Every failure names the table and the row.
//!
//! Two ways in: [`MapBundle::open`] reads and checks everything (mapping rewrites the
//! whole map), [`MapCatalog::open`] reads the catalog and leaves the per-image rows to a
//! [`super::FeatureStore`], which checks each row when a query reads it.

use std::collections::BTreeMap;
use std::path::Path;

use nalgebra::Vector3;
use rusqlite::types::FromSql;
use rusqlite::{Connection, OpenFlags, OptionalExtension, Row};

use crate::network_calibration::NetworkCalibration;
use super::{Retrieval, BuildConfig, Codebook, ExtractorRecord, ImageFeatures, MapBundle, MapCatalog, MapImage, MapPoint, ModelRecord, Observation, SCHEMA_VERSION};
use crate::blob;
use crate::camera::{Camera, CameraModel, IntrinsicsSource};
use crate::features::{FeatureSet, Keypoint};
use crate::geometry::Pose;
use crate::retrieval::index::SignCodes;
use crate::semantics::{LabelSet, UNLABELED};
use crate::{Error, Result};

/// Metadata every bundle of this schema has.
const METADATA_KEYS: [&str; 8] = ["schema_version", "tool_version", "created_at", "config", "models", "global_descriptor_kind", "table_rows", "network_calibration"];

/// The tables the catalog is read from (whole, at open, with their row counts checked).
const CATALOG_TABLES: [&str; 7] = ["labels", "cameras", "extractors", "images", "global_descriptors", "codebook", "retrieval_codes"];

/// The columns of a 3D point, in the order [`Reader::point_from_row`] reads them.
const POINT_COLUMNS: &str = "point_id, x, y, z, r, g, b, reprojection_error, label, vote_share, num_observations";

pub(super) struct Reader<'a> {
    pub(super) db: &'a Connection,
    pub(super) path: &'a Path,
}

/// The row of a table being read, for error messages.
type Place<'p> = &'p dyn Fn() -> String;

impl Reader<'_> {
    pub(super) fn damaged(&self, place: impl Into<String>, reason: impl Into<String>) -> Error {
        Error::Bundle { path: self.path.to_path_buf(), place: place.into(), reason: reason.into() }
    }

    /// Column `column` of `row`, or an error that names the row.
    pub(super) fn get<T: FromSql>(&self, row: &Row, column: usize, place: Place) -> Result<T> {
        row.get(column).map_err(|e| self.damaged(place(), e.to_string()))
    }

    /// Runs `sql` and hands each row to `each`.
    pub(super) fn for_each_row(&self, table: &str, sql: &str, mut each: impl FnMut(&Row) -> Result<()>) -> Result<()> {
        let sql_err = |e: rusqlite::Error| self.damaged(format!("table {table}"), e.to_string());
        let mut stmt = self.db.prepare(sql).map_err(sql_err)?;
        let mut rows = stmt.query([]).map_err(sql_err)?;
        while let Some(row) = rows.next().map_err(sql_err)? {
            each(row)?;
        }
        Ok(())
    }

    /// The id in column 0 of a row of `table`, which must be `expected` (ids run 0, 1, ...),
    /// and the name of the row for messages.
    fn sequential_id(&self, row: &Row, table: &str, what: &str, expected: usize) -> Result<(i64, String)> {
        let id: i64 = self.get(row, 0, &|| format!("table {table}"))?;
        let place = format!("table {table}, {what} {id}");
        if id != expected as i64 {
            return Err(self.damaged(place, format!("{what} ids must run 0, 1, ...; expected {expected}")));
        }
        Ok((id, place))
    }

    /// A blob of whole values of `T`, `expected` of them when given.
    fn array<T: bytemuck::Pod>(&self, row: &Row, column: usize, expected: Option<usize>, place: Place) -> Result<Vec<T>> {
        let bytes: Vec<u8> = self.get(row, column, place)?;
        let values = blob::from_bytes::<T>(&bytes).ok_or_else(|| self.damaged(place(), format!("a blob of {} bytes is not a whole number of values", bytes.len())))?;
        match expected {
            Some(n) if values.len() != n => Err(self.damaged(place(), format!("a blob holds {} values where {n} are expected", values.len()))),
            _ => Ok(values),
        }
    }

    fn metadata(&self) -> Result<BTreeMap<String, String>> {
        let mut meta = BTreeMap::new();
        self.for_each_row("metadata", "SELECT key, value FROM metadata", |row| {
            let key: String = self.get(row, 0, &|| "table metadata".into())?;
            let value: String = self.get(row, 1, &|| format!("table metadata, key {key}"))?;
            meta.insert(key, value);
            Ok(())
        })?;
        if let Some(missing) = METADATA_KEYS.iter().find(|k| !meta.contains_key(**k)) {
            return Err(self.damaged("table metadata", format!("no '{missing}'")));
        }
        Ok(meta)
    }

    /// The row count of every table when the bundle was written.
    fn table_rows(&self, meta: &BTreeMap<String, String>) -> Result<BTreeMap<String, usize>> {
        let written: BTreeMap<String, usize> = serde_json::from_str(&meta["table_rows"]).map_err(|e| self.damaged("table metadata, key table_rows", e.to_string()))?;
        if let Some(table) = written.keys().find(|table| !super::write::SCHEMA.contains(&format!("CREATE TABLE {table} ("))) {
            return Err(self.damaged("table metadata, key table_rows", format!("names an unknown table '{table}'")));
        }
        Ok(written)
    }

    /// Each of `tables` has the rows it was written with (counting a table reads it all).
    fn check_row_counts(&self, written: &BTreeMap<String, usize>, tables: &[&str]) -> Result<()> {
        for (table, n) in written.iter().filter(|(t, _)| tables.contains(&t.as_str())) {
            let count: i64 = self
                .db
                .query_row(&format!("SELECT COUNT(*) FROM {table}"), [], |r| r.get(0))
                .map_err(|e| self.damaged(format!("table {table}"), e.to_string()))?;
            if count != *n as i64 {
                return Err(self.damaged(format!("table {table}"), format!("{count} rows, but the bundle was written with {n}")));
            }
        }
        Ok(())
    }

    fn labels(&self) -> Result<LabelSet> {
        let mut labels = LabelSet::default();
        self.for_each_row("labels", "SELECT label_id, name, dynamic FROM labels ORDER BY label_id", |row| {
            let (id, name) = self.sequential_id(row, "labels", "label", labels.names.len())?;
            let place = || name.clone();
            if id >= UNLABELED as i64 {
                return Err(self.damaged(place(), format!("at most {UNLABELED} labels")));
            }
            labels.names.push(self.get(row, 1, &place)?);
            labels.dynamic.push(match self.get::<i64>(row, 2, &place)? {
                0 => false,
                1 => true,
                other => return Err(self.damaged(place(), format!("dynamic is {other}, not 0 or 1"))),
            });
            Ok(())
        })?;
        Ok(labels)
    }

    fn cameras(&self) -> Result<BTreeMap<u32, Camera>> {
        let mut cameras = BTreeMap::new();
        self.for_each_row("cameras", "SELECT camera_id, model, width, height, params FROM cameras", |row| {
            let id: u32 = self.get(row, 0, &|| "table cameras".into())?;
            let place = || format!("table cameras, camera {id}");
            let model: String = self.get(row, 1, &place)?;
            let model = CameraModel::from_name(&model).ok_or_else(|| self.damaged(place(), format!("unknown camera model '{model}'")))?;
            let (width, height): (u32, u32) = (self.get(row, 2, &place)?, self.get(row, 3, &place)?);
            let params = self.array::<f64>(row, 4, None, &place)?;
            let camera = Camera::new(model, width, height, params).map_err(|e| self.damaged(place(), e.to_string()))?;
            if width == 0 || height == 0 {
                return Err(self.damaged(place(), format!("size {width}x{height}")));
            }
            cameras.insert(id, camera);
            Ok(())
        })?;
        Ok(cameras)
    }

    fn extractors(&self) -> Result<Vec<ExtractorRecord>> {
        let mut out: Vec<ExtractorRecord> = Vec::new();
        self.for_each_row("extractors", "SELECT extractor_id, name, dim, fingerprint, descriptor_space FROM extractors ORDER BY extractor_id", |row| {
            let (_, name) = self.sequential_id(row, "extractors", "extractor", out.len())?;
            let place = || name.clone();
            let dim: i64 = self.get(row, 2, &place)?;
            if !(1..=65_536).contains(&dim) {
                return Err(self.damaged(place(), format!("descriptor dimension {dim}")));
            }
            out.push(ExtractorRecord { name: self.get(row, 1, &place)?, dim: dim as usize, fingerprint: self.get(row, 3, &place)?, descriptor_space: self.get(row, 4, &place)? });
            Ok(())
        })?;
        Ok(out)
    }

    fn images(&self) -> Result<Vec<MapImage>> {
        let mut images: Vec<MapImage> = Vec::new();
        let sql = "SELECT image_id, name, camera_id, registered, qw, qx, qy, qz, tx, ty, tz, content_sha256, intrinsics_source, exif_camera FROM images ORDER BY image_id";
        self.for_each_row("images", sql, |row| {
            let (_, name) = self.sequential_id(row, "images", "image", images.len())?;
            let place = || name.clone();
            let pose = match self.get::<i64>(row, 3, &place)? {
                0 => None,
                1 => {
                    let mut v = [0f64; 7];
                    for (k, slot) in v.iter_mut().enumerate() {
                        *slot = self.get(row, 4 + k, &place)?;
                    }
                    let q_norm = v[..4].iter().map(|x| x * x).sum::<f64>().sqrt();
                    if v.iter().any(|x| !x.is_finite()) || q_norm <= 1e-9 {
                        return Err(self.damaged(place(), "the pose is not a finite rotation and translation"));
                    }
                    Some(Pose::from_qt([v[0], v[1], v[2], v[3]], [v[4], v[5], v[6]]))
                }
                other => return Err(self.damaged(place(), format!("registered is {other}, not 0 or 1"))),
            };
            let source: String = self.get(row, 12, &place)?;
            let intrinsics_source = IntrinsicsSource::from_name(&source).ok_or_else(|| self.damaged(place(), format!("unknown intrinsics source '{source}'")))?;
            images.push(MapImage {
                name: self.get(row, 1, &place)?,
                camera_id: self.get(row, 2, &place)?,
                pose,
                content_sha256: self.get(row, 11, &place)?,
                intrinsics_source,
                exif_camera: self.get(row, 13, &place)?,
            });
            Ok(())
        })?;
        Ok(images)
    }

    /// The keypoints and descriptors of one image, one row per extractor, in order.
    pub(super) fn image_features(&self, image: usize, extractors: &[ExtractorRecord]) -> Result<Vec<ImageFeatures>> {
        let sql_err = |table: &str, e: rusqlite::Error| self.damaged(format!("table {table}, image {image}"), e.to_string());
        let missing = |table: &str, x: usize| self.damaged(format!("table {table}, image {image}, extractor {x}"), "no such row (one row per image and extractor)");
        let mut keypoints = self.db.prepare_cached("SELECT extractor_id, count, xy, scale, scores, labels, point_ids FROM keypoints WHERE image_id = ?1 ORDER BY extractor_id").map_err(|e| sql_err("keypoints", e))?;
        let mut descriptors = self.db.prepare_cached("SELECT extractor_id, dim, data FROM descriptors WHERE image_id = ?1 ORDER BY extractor_id").map_err(|e| sql_err("descriptors", e))?;
        let mut kp_rows = keypoints.query([image as i64]).map_err(|e| sql_err("keypoints", e))?;
        let mut desc_rows = descriptors.query([image as i64]).map_err(|e| sql_err("descriptors", e))?;
        let mut out = Vec::with_capacity(extractors.len());
        for (x, extractor) in extractors.iter().enumerate() {
            let kp = kp_rows.next().map_err(|e| sql_err("keypoints", e))?.ok_or_else(|| missing("keypoints", x))?;
            let place = || format!("table keypoints, image {image}, extractor {x}");
            if self.get::<i64>(kp, 0, &place)? != x as i64 {
                return Err(missing("keypoints", x));
            }
            let n = usize::try_from(self.get::<i64>(kp, 1, &place)?).map_err(|_| self.damaged(place(), "negative count"))?;
            let xy = self.array::<f32>(kp, 2, Some(2 * n), &place)?;
            let scale = self.array::<f32>(kp, 3, Some(n), &place)?;
            let scores = self.array::<f32>(kp, 4, Some(3 * n), &place)?;
            let labels = self.array::<u8>(kp, 5, Some(n), &place)?;
            let point_ids = self.array::<i64>(kp, 6, Some(n), &place)?;
            if xy.iter().any(|v| !v.is_finite()) {
                return Err(self.damaged(place(), "a keypoint position is not finite"));
            }
            let keypoints = (0..n)
                .map(|j| Keypoint { x: xy[2 * j], y: xy[2 * j + 1], scale: scale[j], score: scores[3 * j], reliability: scores[3 * j + 1], repeatability: scores[3 * j + 2] })
                .collect();
            let desc = desc_rows.next().map_err(|e| sql_err("descriptors", e))?.ok_or_else(|| missing("descriptors", x))?;
            let place = || format!("table descriptors, image {image}, extractor {x}");
            if self.get::<i64>(desc, 0, &place)? != x as i64 {
                return Err(missing("descriptors", x));
            }
            let dim: i64 = self.get(desc, 1, &place)?;
            if dim != extractor.dim as i64 {
                return Err(self.damaged(place(), format!("dimension {dim}, but extractor {x} has {}", extractor.dim)));
            }
            let bytes: Vec<u8> = self.get(desc, 2, &place)?;
            let descriptors = blob::from_f16_bytes(&bytes).filter(|d| d.len() == n * extractor.dim).ok_or_else(|| self.damaged(place(), format!("{} bytes of descriptors for {n} keypoints of dimension {dim}", bytes.len())))?;
            let features = FeatureSet { extractor: extractor.name.clone(), dim: extractor.dim, keypoints, descriptors, patches: Vec::new() };
            out.push(ImageFeatures { features, labels, point_ids });
        }
        Ok(out)
    }

    /// A row of the points3d table (columns [`POINT_COLUMNS`]).
    fn point_from_row(&self, row: &Row, place: Place) -> Result<MapPoint> {
        let xyz = Vector3::new(self.get(row, 1, place)?, self.get(row, 2, place)?, self.get(row, 3, place)?);
        if !xyz.iter().all(|v: &f64| v.is_finite()) {
            return Err(self.damaged(place(), "the position is not finite"));
        }
        Ok(MapPoint {
            xyz,
            rgb: [self.get(row, 4, place)?, self.get(row, 5, place)?, self.get(row, 6, place)?],
            reprojection_error: self.get(row, 7, place)?,
            label: self.get(row, 8, place)?,
            vote_share: self.get::<f64>(row, 9, place)? as f32,
            num_observations: self.get(row, 10, place)?,
        })
    }

    /// The 3D point `id`, which a keypoint named by `referrer` carries.
    pub(super) fn point(&self, id: i64, referrer: Place) -> Result<MapPoint> {
        let place = || format!("table points3d, point {id}");
        let sql_err = |e: rusqlite::Error| self.damaged(place(), e.to_string());
        let mut stmt = self.db.prepare_cached(&format!("SELECT {POINT_COLUMNS} FROM points3d WHERE point_id = ?1")).map_err(sql_err)?;
        let mut rows = stmt.query([id]).map_err(sql_err)?;
        match rows.next().map_err(sql_err)? {
            Some(row) => self.point_from_row(row, &place),
            None => Err(self.damaged(place(), format!("no such row, but {} carries it", referrer()))),
        }
    }

    fn points(&self) -> Result<Vec<MapPoint>> {
        let mut points: Vec<MapPoint> = Vec::new();
        self.for_each_row("points3d", &format!("SELECT {POINT_COLUMNS} FROM points3d ORDER BY point_id"), |row| {
            let (_, name) = self.sequential_id(row, "points3d", "point", points.len())?;
            points.push(self.point_from_row(row, &|| name.clone())?);
            Ok(())
        })?;
        Ok(points)
    }

    fn observations(&self) -> Result<Vec<Observation>> {
        let mut out = Vec::new();
        self.for_each_row("observations", "SELECT rowid, point_id, image_id, extractor_id, keypoint_index FROM observations", |row| {
            let rowid: i64 = self.get(row, 0, &|| "table observations".into())?;
            let place = || format!("table observations, row {rowid}");
            out.push(Observation { point_id: self.get(row, 1, &place)?, image: self.get(row, 2, &place)?, extractor: self.get(row, 3, &place)?, keypoint: self.get(row, 4, &place)? });
            Ok(())
        })?;
        Ok(out)
    }

    /// The sign codes of the global descriptors (one row per image, as the descriptors'),
    /// with the descriptors' dimension; none when the bundle has no codes for every image
    /// (bundles written before they existed have none).
    fn retrieval_codes(&self, images: usize, rows: &BTreeMap<String, usize>) -> Result<Option<SignCodes>> {
        if rows.get("retrieval_codes").copied().unwrap_or(0) != images || rows.get("global_descriptors").copied() != Some(images) {
            return Ok(None);
        }
        let place = || "table global_descriptors, image 0".to_string();
        let bytes: i64 = self.db.query_row("SELECT length(data) FROM global_descriptors WHERE image_id = 0", [], |r| r.get(0)).map_err(|e| self.damaged(place(), e.to_string()))?;
        let dim = (bytes / 4) as usize;
        if dim == 0 || !dim.is_multiple_of(64) {
            return Err(self.damaged(place(), format!("descriptors of {dim} values cannot have sign codes, which the bundle holds")));
        }
        let mut words = Vec::with_capacity(images * dim / 64);
        self.for_each_row("retrieval_codes", "SELECT image_id, data FROM retrieval_codes ORDER BY image_id", |row| {
            let (_, place) = self.sequential_id(row, "retrieval_codes", "image", words.len() / (dim / 64))?;
            words.extend(self.array::<u64>(row, 1, Some(dim / 64), &|| place.clone())?);
            Ok(())
        })?;
        SignCodes::from_words(words, dim).map(Some).map_err(|e| self.damaged("table retrieval_codes", e.to_string()))
    }

    /// The stored sign codes, when there are any, are those of the global descriptors.
    fn check_retrieval_codes(&self, catalog: &MapCatalog, rows: &BTreeMap<String, usize>) -> Result<()> {
        if rows.get("retrieval_codes").copied().unwrap_or(0) == 0 {
            return Ok(());
        }
        let codes = self.retrieval_codes(catalog.images.len(), rows)?.ok_or_else(|| self.damaged("table retrieval_codes", "codes for only some of the images"))?;
        let words = codes.dim() / 64;
        let stored = codes.words();
        for (image, g) in catalog.global_descriptors.iter().enumerate() {
            if g.len() != codes.dim() || crate::retrieval::index::sign_words(g) != stored[image * words..(image + 1) * words] {
                return Err(self.damaged(format!("table retrieval_codes, image {image}"), "the code is not that of the image's global descriptor"));
            }
        }
        Ok(())
    }

    /// Image `image`'s global descriptor, of `dim` values.
    pub(super) fn global_descriptor(&self, image: usize, dim: usize) -> Result<Vec<f32>> {
        let place = || format!("table global_descriptors, image {image}");
        let mut found = None;
        self.for_each_row("global_descriptors", &format!("SELECT data FROM global_descriptors WHERE image_id = {image}"), |row| {
            found = Some(self.array::<f32>(row, 0, Some(dim), &place)?);
            Ok(())
        })?;
        found.ok_or_else(|| self.damaged(place(), "no such row"))
    }

    /// One global descriptor per image, all of one dimension.
    fn global_descriptors(&self, images: usize) -> Result<(Vec<Vec<f32>>, usize)> {
        let mut out = vec![Vec::new(); images];
        self.for_each_row("global_descriptors", "SELECT image_id, data FROM global_descriptors", |row| {
            let id: i64 = self.get(row, 0, &|| "table global_descriptors".into())?;
            let place = || format!("table global_descriptors, image {id}");
            let slot = usize::try_from(id).ok().and_then(|i| out.get_mut(i)).ok_or_else(|| self.damaged(place(), format!("there is no image {id}")))?;
            *slot = self.array::<f32>(row, 1, None, &place)?;
            Ok(())
        })?;
        let dim = out.first().map(Vec::len).unwrap_or(0);
        if let Some(i) = out.iter().position(|g| g.len() != dim || g.is_empty()) {
            return Err(self.damaged(format!("table global_descriptors, image {i}"), format!("{} values where every image has {dim}", out[i].len())));
        }
        Ok((out, dim))
    }

    fn codebook(&self) -> Result<Option<Codebook>> {
        let mut out = None;
        self.for_each_row("codebook", "SELECT kind, extractor, rows, dim, data FROM codebook", |row| {
            let kind: String = self.get(row, 0, &|| "table codebook".into())?;
            let place = || format!("table codebook, kind {kind}");
            let (rows, dim): (i64, i64) = (self.get(row, 2, &place)?, self.get(row, 3, &place)?);
            if rows < 1 || !(1..=65_536).contains(&dim) {
                return Err(self.damaged(place(), format!("{rows} rows of dimension {dim}")));
            }
            let centroids = self.array::<f32>(row, 4, Some((rows * dim) as usize), &place)?;
            out = Some(Codebook { kind: kind.clone(), extractor: self.get(row, 1, &place)?, dim: dim as usize, centroids });
            Ok(())
        })?;
        Ok(out)
    }
}

impl Reader<'_> {
    /// A read-only connection to the bundle at `path`, of this schema version.
    pub(super) fn connect(path: &Path) -> Result<Connection> {
        if !path.is_file() {
            return Err(Error::Invalid(format!("map bundle {} does not exist (build one with `mapper build`)", path.display())));
        }
        let not_bundle = |why: String| Error::Invalid(format!("{} is not a readable map bundle: {why}", path.display()));
        let db = Connection::open_with_flags(path, OpenFlags::SQLITE_OPEN_READ_ONLY).map_err(|e| not_bundle(e.to_string()))?;
        let version: Option<String> =
            db.query_row("SELECT value FROM metadata WHERE key = 'schema_version'", [], |r| r.get(0)).optional().map_err(|e| not_bundle(e.to_string()))?;
        let version: u32 = version.as_deref().and_then(|v| v.parse().ok()).ok_or_else(|| not_bundle("table metadata has no schema_version".into()))?;
        if version != SCHEMA_VERSION {
            return Err(Error::Invalid(format!(
                "map bundle {} has schema version {version}, but this tool reads version {SCHEMA_VERSION}; rebuild it with this version's `mapper build`",
                path.display()
            )));
        }
        Ok(db)
    }

    /// The catalog, every row of its tables checked, with the row counts of every table
    /// and the recorded scene scale (absent in bundles written before it was recorded).
    pub(super) fn catalog(&self, retrieval: Retrieval) -> Result<(MapCatalog, BTreeMap<String, usize>, Option<f64>)> {
        let meta = self.metadata()?;
        let rows = self.table_rows(&meta)?;
        self.check_row_counts(&rows, &CATALOG_TABLES)?;
        let json = |key: &str| -> Result<serde_json::Value> { serde_json::from_str(&meta[key]).map_err(|e| self.damaged(format!("table metadata, key {key}"), e.to_string())) };
        let config: BuildConfig = serde_json::from_value(json("config")?).map_err(|e| self.damaged("table metadata, key config", e.to_string()))?;
        let models: Vec<ModelRecord> = serde_json::from_value(json("models")?).map_err(|e| self.damaged("table metadata, key models", e.to_string()))?;
        let network_calibration: NetworkCalibration =
            serde_json::from_value(json("network_calibration")?).map_err(|e| self.damaged("table metadata, key network_calibration", e.to_string()))?;
        // Bundles written before lineage was recorded have none.
        let lineage: Vec<super::LineageEntry> = match meta.get("lineage") {
            Some(text) => serde_json::from_str(text).map_err(|e| self.damaged("table metadata, key lineage", e.to_string()))?,
            None => Vec::new(),
        };
        let scene_scale = match meta.get("scene_scale") {
            Some(text) => Some(text.parse::<f64>().ok().filter(|s| s.is_finite() && *s > 0.0).ok_or_else(|| self.damaged("table metadata, key scene_scale", format!("'{text}' is not a positive number")))?),
            None => None,
        };
        let images = self.images()?;
        let codes = match retrieval {
            Retrieval::Exact => None,
            Retrieval::Codes { min_images } if images.len() < min_images => None,
            Retrieval::Codes { .. } => self.retrieval_codes(images.len(), &rows)?,
        };
        let (global_descriptors, global_descriptor_dim) = match &codes {
            Some(c) => (Vec::new(), c.dim()),
            None => self.global_descriptors(images.len())?,
        };
        let catalog = MapCatalog {
            tool_version: meta["tool_version"].clone(),
            created_at: meta["created_at"].clone(),
            config,
            models,
            labels: self.labels()?,
            cameras: self.cameras()?,
            extractors: self.extractors()?,
            images,
            global_descriptor_kind: meta["global_descriptor_kind"].clone(),
            global_descriptor_dim,
            global_descriptors,
            retrieval_codes: codes,
            codebook: self.codebook()?,
            network_calibration,
            lineage,
        };
        catalog.validate().map_err(|(place, reason)| self.damaged(place, reason))?;
        Ok((catalog, rows, scene_scale))
    }

    /// The scene scale of a bundle that did not record it, from the observations that
    /// [`MapBundle::scene_scale`] samples (row k of the table is observation k - 1), in
    /// one pass over the observations table.
    pub(super) fn sampled_scene_scale(&self, catalog: &MapCatalog, observations: usize) -> Result<f64> {
        let step = super::scene_scale_step(observations);
        let sql = format!("SELECT o.image_id, p.x, p.y, p.z FROM observations o JOIN points3d p ON p.point_id = o.point_id WHERE (o.rowid - 1) % {step} = 0 ORDER BY o.rowid");
        let mut pairs = Vec::new();
        self.for_each_row("observations", &sql, |row| {
            let place = || "table observations".to_string();
            let image: i64 = self.get(row, 0, &place)?;
            let xyz = Vector3::new(self.get(row, 1, &place)?, self.get(row, 2, &place)?, self.get(row, 3, &place)?);
            if let Some(pose) = usize::try_from(image).ok().and_then(|i| catalog.images.get(i)).and_then(|im| im.pose) {
                pairs.push((pose, xyz));
            }
            Ok(())
        })?;
        Ok(super::median_camera_distance(pairs.into_iter()))
    }
}

impl MapBundle {
    /// Opens a whole bundle, checking that it is one, of this schema version, and whole:
    /// the SQLite file's integrity, every row of every table, and what the tables say
    /// about each other.
    pub fn open(path: &Path) -> Result<Self> {
        let db = Reader::connect(path)?;
        let reader = Reader { db: &db, path };
        let check: String = db.query_row("PRAGMA quick_check", [], |r| r.get(0)).map_err(|e| reader.damaged("the SQLite file", e.to_string()))?;
        if check != "ok" {
            return Err(reader.damaged("the SQLite file", format!("integrity check failed ({check}); the file is truncated or damaged")));
        }
        let (catalog, table_rows, _) = reader.catalog(super::Retrieval::Exact)?;
        reader.check_row_counts(&table_rows, &["keypoints", "descriptors", "points3d", "observations"])?;
        reader.check_retrieval_codes(&catalog, &table_rows)?;
        let features = (0..catalog.images.len()).map(|i| reader.image_features(i, &catalog.extractors)).collect::<Result<Vec<_>>>()?;
        let bundle = MapBundle { catalog, features, points: reader.points()?, observations: reader.observations()? };
        bundle.validate().map_err(|(place, reason)| reader.damaged(place, reason))?;
        Ok(bundle)
    }
}
