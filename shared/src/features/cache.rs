//! A feature cache: keypoints and descriptors keyed by the image's content hash and the
//! extractor's fingerprint (model sha256 and settings), plus keypoint labels keyed by the
//! segmentation model too, and other network outputs (depth maps, global descriptors) as
//! numbers keyed by their model's fingerprint. Rebuilding a map after one image changed
//! recomputes that image only; re-localizing the same queries with other settings runs no
//! network. One SQLite file; a damaged cache is reported, never trusted.

use std::path::{Path, PathBuf};

use rusqlite::{params, Connection, OptionalExtension};

use super::{FeatureSet, Keypoint};
use crate::{Error, Result};

pub struct FeatureCache {
    db: Connection,
    path: PathBuf,
}

fn blob_f32(v: impl IntoIterator<Item = f32>) -> Vec<u8> {
    v.into_iter().flat_map(f32::to_le_bytes).collect()
}

fn f32s(b: &[u8]) -> Vec<f32> {
    b.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
}

/// The key of keypoint labels: they depend on the extractor (its fingerprint) and the
/// segmentation model (its sha256). The mapper and the localizer share it.
pub fn labels_fingerprint(extractor_fingerprint: &str, segmenter_sha256: &str) -> String {
    format!("{extractor_fingerprint}+{segmenter_sha256}")
}

impl FeatureCache {
    pub fn open(path: &Path) -> Result<Self> {
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        }
        let err = |e: rusqlite::Error| Error::Invalid(format!("feature cache {}: {e} (delete the file to start afresh)", path.display()));
        let db = Connection::open(path).map_err(err)?;
        db.execute_batch(
            "PRAGMA journal_mode = WAL;
             CREATE TABLE IF NOT EXISTS features (image_sha256 TEXT NOT NULL, fingerprint TEXT NOT NULL, extractor TEXT NOT NULL,
                dim INTEGER NOT NULL, keypoints BLOB NOT NULL, descriptors BLOB NOT NULL, PRIMARY KEY (image_sha256, fingerprint));
             CREATE TABLE IF NOT EXISTS labels (image_sha256 TEXT NOT NULL, fingerprint TEXT NOT NULL, labels BLOB NOT NULL,
                PRIMARY KEY (image_sha256, fingerprint));
             CREATE TABLE IF NOT EXISTS outputs (image_sha256 TEXT NOT NULL, fingerprint TEXT NOT NULL, value BLOB NOT NULL,
                PRIMARY KEY (image_sha256, fingerprint));",
        )
        .map_err(err)?;
        Ok(FeatureCache { db, path: path.to_path_buf() })
    }

    fn err(&self) -> impl Fn(rusqlite::Error) -> Error + '_ {
        move |e| Error::Invalid(format!("feature cache {}: {e} (delete the file to start afresh)", self.path.display()))
    }

    pub fn get_features(&self, image_sha256: &str, fingerprint: &str) -> Result<Option<FeatureSet>> {
        let row: Option<(String, i64, Vec<u8>, Vec<u8>)> = self
            .db
            .query_row(
                "SELECT extractor, dim, keypoints, descriptors FROM features WHERE image_sha256 = ?1 AND fingerprint = ?2",
                params![image_sha256, fingerprint],
                |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?, r.get(3)?)),
            )
            .optional()
            .map_err(self.err())?;
        let Some((extractor, dim, kp, desc)) = row else { return Ok(None) };
        let kp = f32s(&kp);
        let descriptors = f32s(&desc);
        let dim = dim as usize;
        if !kp.len().is_multiple_of(6) || descriptors.len() != kp.len() / 6 * dim {
            return Ok(None);
        }
        let keypoints = kp
            .chunks_exact(6)
            .map(|c| Keypoint { x: c[0], y: c[1], scale: c[2], score: c[3], reliability: c[4], repeatability: c[5] })
            .collect();
        Ok(Some(FeatureSet { extractor, dim, keypoints, descriptors }))
    }

    pub fn put_features(&self, image_sha256: &str, fingerprint: &str, set: &FeatureSet) -> Result<()> {
        let kp = blob_f32(set.keypoints.iter().flat_map(|k| [k.x, k.y, k.scale, k.score, k.reliability, k.repeatability]));
        self.db
            .execute(
                "INSERT OR REPLACE INTO features VALUES (?1, ?2, ?3, ?4, ?5, ?6)",
                params![image_sha256, fingerprint, set.extractor, set.dim as i64, kp, blob_f32(set.descriptors.iter().copied())],
            )
            .map_err(self.err())?;
        Ok(())
    }

    pub fn get_labels(&self, image_sha256: &str, fingerprint: &str) -> Result<Option<Vec<u8>>> {
        self.db
            .query_row("SELECT labels FROM labels WHERE image_sha256 = ?1 AND fingerprint = ?2", params![image_sha256, fingerprint], |r| r.get(0))
            .optional()
            .map_err(self.err())
    }

    pub fn put_labels(&self, image_sha256: &str, fingerprint: &str, labels: &[u8]) -> Result<()> {
        self.db
            .execute("INSERT OR REPLACE INTO labels VALUES (?1, ?2, ?3)", params![image_sha256, fingerprint, labels])
            .map_err(self.err())?;
        Ok(())
    }

    /// A network output stored as numbers by [`FeatureCache::put_output`].
    pub fn get_output(&self, image_sha256: &str, fingerprint: &str) -> Result<Option<Vec<f32>>> {
        let blob: Option<Vec<u8>> = self
            .db
            .query_row("SELECT value FROM outputs WHERE image_sha256 = ?1 AND fingerprint = ?2", params![image_sha256, fingerprint], |r| r.get(0))
            .optional()
            .map_err(self.err())?;
        Ok(blob.filter(|b| b.len() % 4 == 0).map(|b| f32s(&b)))
    }

    pub fn put_output(&self, image_sha256: &str, fingerprint: &str, value: &[f32]) -> Result<()> {
        self.db
            .execute("INSERT OR REPLACE INTO outputs VALUES (?1, ?2, ?3)", params![image_sha256, fingerprint, blob_f32(value.iter().copied())])
            .map_err(self.err())?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_features_and_labels() {
        let dir = std::env::temp_dir().join(format!("semloc-cache-{}", std::process::id()));
        let cache = FeatureCache::open(&dir.join("c.sqlite")).unwrap();
        let mut set = FeatureSet::new("r2d2", 2);
        set.keypoints.push(Keypoint { x: 1.0, y: 2.0, scale: 1.5, score: 0.5, reliability: 0.9, repeatability: 0.8 });
        set.descriptors = vec![0.6, 0.8];
        assert!(cache.get_features("abc", "fp").unwrap().is_none());
        cache.put_features("abc", "fp", &set).unwrap();
        assert_eq!(cache.get_features("abc", "fp").unwrap(), Some(set));
        assert!(cache.get_features("abc", "other").unwrap().is_none());
        cache.put_labels("abc", "fp+seg", &[3, 255]).unwrap();
        assert_eq!(cache.get_labels("abc", "fp+seg").unwrap(), Some(vec![3, 255]));
        assert!(cache.get_output("abc", "depth").unwrap().is_none());
        cache.put_output("abc", "depth", &[2.0, 1.0, 0.5, 0.5, 7.0, 8.0]).unwrap();
        assert_eq!(cache.get_output("abc", "depth").unwrap(), Some(vec![2.0, 1.0, 0.5, 0.5, 7.0, 8.0]));
        std::fs::remove_dir_all(&dir).ok();
    }
}
