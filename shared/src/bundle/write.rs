//! Writing a bundle: one transaction into a temporary file, renamed into place.

use std::path::Path;

use rusqlite::{params, Connection, Transaction};

use super::{MapBundle, SCHEMA_VERSION};
use crate::blob;
use crate::{Error, Result};

pub(super) const SCHEMA: &str = "
CREATE TABLE metadata (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE labels (label_id INTEGER PRIMARY KEY, name TEXT NOT NULL, dynamic INTEGER NOT NULL);
CREATE TABLE cameras (camera_id INTEGER PRIMARY KEY, model TEXT NOT NULL, width INTEGER NOT NULL, height INTEGER NOT NULL, params BLOB NOT NULL);
CREATE TABLE extractors (extractor_id INTEGER PRIMARY KEY, name TEXT NOT NULL UNIQUE, dim INTEGER NOT NULL, fingerprint TEXT NOT NULL, descriptor_space TEXT NOT NULL);
CREATE TABLE images (image_id INTEGER PRIMARY KEY, name TEXT NOT NULL UNIQUE, camera_id INTEGER NOT NULL REFERENCES cameras,
    registered INTEGER NOT NULL, qw REAL, qx REAL, qy REAL, qz REAL, tx REAL, ty REAL, tz REAL,
    content_sha256 TEXT NOT NULL, intrinsics_source TEXT NOT NULL, exif_camera TEXT);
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
CREATE TABLE retrieval_codes (image_id INTEGER PRIMARY KEY, data BLOB NOT NULL);
";

impl MapBundle {
    /// Writes the bundle to a temporary file and renames it to `path` when complete.
    pub fn write(&self, path: &Path) -> Result<()> {
        crate::files::write_atomically_with(path, |tmp| self.write_to(tmp))
    }

    fn write_to(&self, path: &Path) -> Result<()> {
        let e = |err: rusqlite::Error| Error::Invalid(format!("cannot write the map bundle {}: {err}", path.display()));
        let encode = |what: &str, r: serde_json::Result<String>| r.map_err(|err| Error::Invalid(format!("cannot encode the bundle's {what}: {err}")));
        let mut db = Connection::open(path).map_err(e)?;
        db.execute_batch("PRAGMA journal_mode = OFF; PRAGMA synchronous = OFF;").map_err(e)?;
        let tx = db.transaction().map_err(e)?;
        tx.execute_batch(SCHEMA).map_err(e)?;
        let meta = [
            ("schema_version", SCHEMA_VERSION.to_string()),
            ("tool_version", self.tool_version.clone()),
            ("created_at", self.created_at.clone()),
            ("config", encode("config", serde_json::to_string(&self.config))?),
            ("models", encode("models", serde_json::to_string(&self.models))?),
            ("global_descriptor_kind", self.global_descriptor_kind.clone()),
            ("table_rows", encode("table rows", serde_json::to_string(&self.table_rows()))?),
            ("network_calibration", encode("network calibration", serde_json::to_string(&self.network_calibration))?),
            ("lineage", encode("lineage", serde_json::to_string(&self.lineage))?),
            // Shortest round-trip text of the f64: read back, it is the same number.
            ("scene_scale", self.scene_scale().to_string()),
        ];
        for (k, v) in meta {
            tx.execute("INSERT INTO metadata VALUES (?1, ?2)", params![k, v]).map_err(e)?;
        }
        for (i, name) in self.labels.names.iter().enumerate() {
            tx.execute("INSERT INTO labels VALUES (?1, ?2, ?3)", params![i as i64, name, self.labels.dynamic[i] as i64]).map_err(e)?;
        }
        for (id, c) in &self.cameras {
            tx.execute("INSERT INTO cameras VALUES (?1, ?2, ?3, ?4, ?5)", params![id, c.model.name(), c.width, c.height, blob::to_bytes(&c.params)]).map_err(e)?;
        }
        for (i, x) in self.extractors.iter().enumerate() {
            tx.execute("INSERT INTO extractors VALUES (?1, ?2, ?3, ?4, ?5)", params![i as i64, x.name, x.dim as i64, x.fingerprint, x.descriptor_space]).map_err(e)?;
        }
        self.write_images(&tx).map_err(e)?;
        self.write_points(&tx).map_err(e)?;
        if let Some(c) = &self.codebook {
            let rows = (c.centroids.len() / c.dim.max(1)) as i64;
            tx.execute("INSERT INTO codebook VALUES (?1, ?2, ?3, ?4, ?5)", params![c.kind, c.extractor, rows, c.dim as i64, blob::to_bytes(&c.centroids)]).map_err(e)?;
        }
        tx.commit().map_err(e)
    }

    /// Images with their keypoints, descriptors and global descriptors.
    fn write_images(&self, tx: &Transaction) -> rusqlite::Result<()> {
        let mut ins_img = tx.prepare("INSERT INTO images VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12, ?13, ?14)")?;
        let mut ins_kp = tx.prepare("INSERT INTO keypoints VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8)")?;
        let mut ins_desc = tx.prepare("INSERT INTO descriptors VALUES (?1, ?2, ?3, ?4)")?;
        let mut ins_g = tx.prepare("INSERT INTO global_descriptors VALUES (?1, ?2)")?;
        let mut ins_codes = tx.prepare("INSERT INTO retrieval_codes VALUES (?1, ?2)")?;
        for (id, (im, features)) in self.images.iter().zip(&self.features).enumerate() {
            let (q, t) = match &im.pose {
                Some(p) => (p.qvec().map(Some), p.tvec().map(Some)),
                None => ([None; 4], [None; 3]),
            };
            let source = im.intrinsics_source.name();
            ins_img.execute(params![id as i64, im.name, im.camera_id, im.pose.is_some() as i64, q[0], q[1], q[2], q[3], t[0], t[1], t[2], im.content_sha256, source, im.exif_camera])?;
            for (x, f) in features.iter().enumerate() {
                let k = &f.features.keypoints;
                let xy: Vec<f32> = k.iter().flat_map(|p| [p.x, p.y]).collect();
                let scale: Vec<f32> = k.iter().map(|p| p.scale).collect();
                let scores: Vec<f32> = k.iter().flat_map(|p| [p.score, p.reliability, p.repeatability]).collect();
                ins_kp.execute(params![
                    id as i64,
                    x as i64,
                    k.len() as i64,
                    blob::to_bytes(&xy),
                    blob::to_bytes(&scale),
                    blob::to_bytes(&scores),
                    f.labels,
                    blob::to_bytes(&f.point_ids)
                ])?;
                ins_desc.execute(params![id as i64, x as i64, f.features.dim as i64, blob::to_f16_bytes(&f.features.descriptors)])?;
            }
            if let Some(g) = self.global_descriptors.get(id).filter(|g| !g.is_empty()) {
                ins_g.execute(params![id as i64, blob::to_bytes(g)])?;
                if self.has_retrieval_codes() {
                    ins_codes.execute(params![id as i64, blob::to_bytes(&crate::retrieval::index::sign_words(g))])?;
                }
            }
        }
        Ok(())
    }

    fn write_points(&self, tx: &Transaction) -> rusqlite::Result<()> {
        let mut ins_pt = tx.prepare("INSERT INTO points3d VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11)")?;
        for (id, p) in self.points.iter().enumerate() {
            ins_pt.execute(params![id as i64, p.xyz.x, p.xyz.y, p.xyz.z, p.rgb[0], p.rgb[1], p.rgb[2], p.reprojection_error, p.label, p.vote_share, p.num_observations])?;
        }
        let mut ins_obs = tx.prepare("INSERT INTO observations VALUES (?1, ?2, ?3, ?4)")?;
        for o in &self.observations {
            ins_obs.execute(params![o.point_id, o.image, o.extractor, o.keypoint])?;
        }
        Ok(())
    }
}
