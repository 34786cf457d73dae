//! The cache of network outputs, and the one way to get a network output for an image:
//! from the cache when it holds it, else computed and stored.
//!
//! One SQLite file holds local features (keypoints and descriptors, keyed by the image's
//! content hash and the extractor's fingerprint: model sha256 and settings), keypoint
//! labels (keyed by the segmentation model too), and other outputs (depth maps, global
//! descriptors) as numbers keyed by their model's fingerprint. Rebuilding a map after one
//! image changed recomputes that image only; re-localizing the same queries with other
//! settings runs no network. A damaged cache is reported, never trusted.

use std::path::{Path, PathBuf};

use ::image::RgbImage;
use rusqlite::{params, Connection, OptionalExtension};

use crate::blob;
use crate::image::ImageSizes;
use crate::depth::{DepthMap, DepthPredictor};
use crate::features::{FeatureSet, Keypoint, LocalFeatureExtractor};
use crate::retrieval::GlobalDescriptorModel;
use crate::model_runtime::TaskNetwork;
use crate::semantics::{LabelMap, Segmenter};
use crate::{Error, Result};

pub struct NetworkOutputCache {
    db: Connection,
    path: PathBuf,
}

/// The key of keypoint labels: they depend on the extractor (its fingerprint) and the
/// segmentation network (its sha256 and the size of the copy it labels).
pub fn labels_fingerprint(extractor_fingerprint: &str, segmenter: &TaskNetwork) -> String {
    format!("{extractor_fingerprint}+{}", segmenter.fingerprint("labels"))
}

/// Values stored per keypoint in the `features` table.
const KEYPOINT_FIELDS: usize = 6;

impl NetworkOutputCache {
    pub fn open(path: &Path) -> Result<Self> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        }
        let err = |e: rusqlite::Error| Error::Cache { path: path.to_path_buf(), reason: e.to_string() };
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
        Ok(NetworkOutputCache { db, path: path.to_path_buf() })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn err(&self) -> impl Fn(rusqlite::Error) -> Error + '_ {
        move |e| Error::Cache { path: self.path.clone(), reason: e.to_string() }
    }

    /// A blob of `table.column` for one image and fingerprint.
    fn get_blob(&self, table: &str, column: &str, image_sha256: &str, fingerprint: &str) -> Result<Option<Vec<u8>>> {
        self.db
            .query_row(
                &format!("SELECT {column} FROM {table} WHERE image_sha256 = ?1 AND fingerprint = ?2"),
                params![image_sha256, fingerprint],
                |r| r.get(0),
            )
            .optional()
            .map_err(self.err())
    }

    /// Features stored by [`NetworkOutputCache::put_features`]; `None` for none, or for a
    /// row whose blobs do not fit together (recomputed then, never trusted).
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
        let (Some(kp), Some(descriptors)) = (blob::from_bytes::<f32>(&kp), blob::from_bytes::<f32>(&desc)) else { return Ok(None) };
        let dim = dim as usize;
        if !kp.len().is_multiple_of(KEYPOINT_FIELDS) || descriptors.len() != kp.len() / KEYPOINT_FIELDS * dim {
            return Ok(None);
        }
        let keypoints = kp
            .chunks_exact(KEYPOINT_FIELDS)
            .map(|c| Keypoint { x: c[0], y: c[1], scale: c[2], score: c[3], reliability: c[4], repeatability: c[5] })
            .collect();
        Ok(Some(FeatureSet { extractor, dim, keypoints, descriptors }))
    }

    pub fn put_features(&self, image_sha256: &str, fingerprint: &str, set: &FeatureSet) -> Result<()> {
        let kp: Vec<f32> = set.keypoints.iter().flat_map(|k| [k.x, k.y, k.scale, k.score, k.reliability, k.repeatability]).collect();
        self.db
            .execute(
                "INSERT OR REPLACE INTO features VALUES (?1, ?2, ?3, ?4, ?5, ?6)",
                params![image_sha256, fingerprint, set.extractor, set.dim as i64, blob::to_bytes(&kp), blob::to_bytes(&set.descriptors)],
            )
            .map_err(self.err())?;
        Ok(())
    }

    pub fn get_labels(&self, image_sha256: &str, fingerprint: &str) -> Result<Option<Vec<u8>>> {
        self.get_blob("labels", "labels", image_sha256, fingerprint)
    }

    pub fn put_labels(&self, image_sha256: &str, fingerprint: &str, labels: &[u8]) -> Result<()> {
        self.db
            .execute("INSERT OR REPLACE INTO labels VALUES (?1, ?2, ?3)", params![image_sha256, fingerprint, labels])
            .map_err(self.err())?;
        Ok(())
    }

    /// A network output stored as numbers by [`NetworkOutputCache::put_output`].
    pub fn get_output(&self, image_sha256: &str, fingerprint: &str) -> Result<Option<Vec<f32>>> {
        Ok(self.get_blob("outputs", "value", image_sha256, fingerprint)?.and_then(|b| blob::from_bytes::<f32>(&b)))
    }

    pub fn put_output(&self, image_sha256: &str, fingerprint: &str, value: &[f32]) -> Result<()> {
        self.db
            .execute("INSERT OR REPLACE INTO outputs VALUES (?1, ?2, ?3)", params![image_sha256, fingerprint, blob::to_bytes(value)])
            .map_err(self.err())?;
        Ok(())
    }
}

/// The networks' outputs for one image, each from the cache when it holds it (and a cache
/// and the image's content hash are given), else computed and stored there.
pub struct ImageOutputs<'a> {
    image: ImageSizes<'a>,
    cache: Option<(&'a NetworkOutputCache, &'a str)>,
    /// The segmentation, run at most once for all extractors' keypoints.
    label_map: Option<LabelMap>,
    /// How many outputs were computed, and how many feature sets came from the cache.
    pub computed: usize,
    pub feature_sets_from_cache: usize,
}

impl<'a> ImageOutputs<'a> {
    pub fn new(image: &'a RgbImage, cache: Option<&'a NetworkOutputCache>, image_sha256: Option<&'a str>) -> Self {
        ImageOutputs { image: ImageSizes::new(image), cache: cache.zip(image_sha256), label_map: None, computed: 0, feature_sets_from_cache: 0 }
    }

    /// `get` from the cache, else `compute` and `put`.
    fn cached<T>(
        &mut self,
        get: impl FnOnce(&NetworkOutputCache, &str) -> Result<Option<T>>,
        compute: impl FnOnce(&mut Self) -> Result<T>,
        put: impl FnOnce(&NetworkOutputCache, &str, &T) -> Result<()>,
    ) -> Result<T> {
        if let Some(v) = self.cache.map(|(c, sha)| get(c, sha)).transpose()?.flatten() {
            return Ok(v);
        }
        self.computed += 1;
        let v = compute(self)?;
        if let Some((c, sha)) = self.cache {
            put(c, sha, &v)?;
        }
        Ok(v)
    }

    pub fn features(&mut self, extractor: &dyn LocalFeatureExtractor) -> Result<FeatureSet> {
        let fp = extractor.fingerprint();
        let computed_before = self.computed;
        let set = self.cached(|c, sha| c.get_features(sha, &fp), |s| extractor.extract_from(&s.image), |c, sha, set| c.put_features(sha, &fp, set))?;
        self.feature_sets_from_cache += (self.computed == computed_before) as usize;
        Ok(set)
    }

    /// The label of each keypoint of `set` (found by the extractor with this fingerprint).
    pub fn keypoint_labels(&mut self, segmenter: &Segmenter, extractor_fingerprint: &str, set: &FeatureSet) -> Result<Vec<u8>> {
        let key = labels_fingerprint(extractor_fingerprint, segmenter.network());
        self.cached(
            |c, sha| Ok(c.get_labels(sha, &key)?.filter(|l| l.len() == set.len())),
            |s| {
                let map = match s.label_map.take() {
                    Some(m) => m,
                    None => segmenter.segment(&s.image)?,
                };
                let labels = set.keypoints.iter().map(|k| map.label_at(k.x, k.y)).collect();
                s.label_map = Some(map);
                Ok(labels)
            },
            |c, sha, l| c.put_labels(sha, &key, l),
        )
    }

    pub fn depth(&mut self, predictor: &DepthPredictor) -> Result<DepthMap> {
        let fp = predictor.fingerprint();
        self.cached(
            |c, sha| Ok(c.get_output(sha, &fp)?.and_then(|v| DepthMap::from_f32s(&v))),
            |s| predictor.predict(&s.image),
            |c, sha, m| c.put_output(sha, &fp, &m.to_f32s()),
        )
    }

    pub fn global_descriptor(&mut self, model: &GlobalDescriptorModel) -> Result<Vec<f32>> {
        let fp = model.fingerprint();
        self.cached(
            |c, sha| Ok(c.get_output(sha, &fp)?.filter(|v| v.len() == model.dim())),
            |s| model.describe(&s.image),
            |c, sha, v| c.put_output(sha, &fp, v),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_features_labels_and_outputs() {
        let dir = tempfile::tempdir().unwrap();
        let cache = NetworkOutputCache::open(&dir.path().join("c.sqlite")).unwrap();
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
    }

    #[test]
    fn a_second_run_takes_the_features_from_the_cache() {
        let dir = tempfile::tempdir().unwrap();
        let cache = NetworkOutputCache::open(&dir.path().join("c.sqlite")).unwrap();
        let image = crate::features::classic::tests::synthetic_image(160, 120, 5);
        let extractor = crate::features::classic::ClassicExtractor::new(crate::features::ExtractionConfig { max_keypoints: 50, ..Default::default() });
        let mut first = ImageOutputs::new(&image, Some(&cache), Some("img"));
        let a = first.features(&extractor).unwrap();
        assert_eq!((first.computed, first.feature_sets_from_cache), (1, 0));
        let mut second = ImageOutputs::new(&image, Some(&cache), Some("img"));
        assert_eq!(second.features(&extractor).unwrap(), a);
        assert_eq!((second.computed, second.feature_sets_from_cache), (0, 1));
        // Without the image's hash nothing is looked up.
        let mut uncached = ImageOutputs::new(&image, Some(&cache), None);
        uncached.features(&extractor).unwrap();
        assert_eq!(uncached.computed, 1);
    }
}
