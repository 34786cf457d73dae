//! The cache of network outputs, and the one way to get a network output for an image:
//! from the cache when it holds it, else computed and stored.
//!
//! One SQLite file holds local features (keypoints and descriptors, keyed by the image's
//! content hash and the extractor's fingerprint: model sha256 and settings), keypoint
//! labels (keyed by the segmentation model too), and other outputs (depth maps, global
//! descriptors) as numbers keyed by their model's fingerprint, and the matches of image
//! pairs (keyed by both images' content hashes and the extractor's and matcher's
//! settings). Rebuilding a map after one image changed recomputes that image only;
//! re-localizing the same queries with other settings runs no network. A damaged cache is
//! reported, never trusted.
//!
//! Because every row is keyed by content, caches written apart (by the `mapper describe`
//! and `mapper match` tasks of a distributed build) merge into one by a union of their
//! rows ([`NetworkOutputCache::merge_from`]).

use std::path::{Path, PathBuf};

use ::image::RgbImage;
use rusqlite::{params, Connection, OptionalExtension};

use crate::blob;
use crate::image::ImageSizes;
use crate::depth::{DepthMap, DepthPredictor};
use crate::features::featuremetric::PATCH_LEN;
use crate::features::{FeatureSet, Keypoint, LocalFeatureExtractor};
use crate::matching::{Match, MatchOptions};
use crate::retrieval::GlobalDescriptorModel;
use crate::model_runtime::TaskNetwork;
use crate::semantics::{LabelMap, Segmenter};
use crate::{Error, Result};

pub struct NetworkOutputCache {
    db: Connection,
    path: PathBuf,
    /// Opened by [`NetworkOutputCache::open_read_only`]: an output it lacks is an error, not computed.
    read_only: bool,
}

/// The tables of a cache, the columns of their keys and of their values.
const TABLES: [(&str, &[&str], &[&str]); 4] = [
    ("features", &["image_sha256", "fingerprint"], &["extractor", "dim", "keypoints", "descriptors"]),
    ("labels", &["image_sha256", "fingerprint"], &["labels"]),
    ("outputs", &["image_sha256", "fingerprint"], &["value"]),
    ("matches", &["image_a_sha256", "image_b_sha256", "fingerprint"], &["matches"]),
];

/// What [`NetworkOutputCache::merge_from`] did with another cache's rows, per table.
#[derive(Clone, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct MergeCounts {
    /// (table, rows added, rows already present with the same value, rows already present
    /// with another value: the first kept).
    pub tables: Vec<(String, usize, usize, usize)>,
}

impl MergeCounts {
    pub fn added(&self) -> usize {
        self.tables.iter().map(|t| t.1).sum()
    }

    pub fn differing(&self) -> usize {
        self.tables.iter().map(|t| t.3).sum()
    }
}

/// The key of a feature set's descriptor patches ([`FeatureSet::patches`]) in the
/// outputs table: they are kept beside the features, only for sets that have them.
fn patches_key(features_fingerprint: &str) -> String {
    format!("{features_fingerprint}/patches")
}

/// The key of one extractor's matches: its fingerprint and how its descriptors are matched.
pub fn matches_fingerprint(extractor_fingerprint: &str, options: &MatchOptions) -> String {
    format!("{extractor_fingerprint}+match:ratio={:?},min_similarity={:?}", options.ratio, options.min_similarity)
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
                PRIMARY KEY (image_sha256, fingerprint));
             CREATE TABLE IF NOT EXISTS matches (image_a_sha256 TEXT NOT NULL, image_b_sha256 TEXT NOT NULL, fingerprint TEXT NOT NULL,
                matches BLOB NOT NULL, PRIMARY KEY (image_a_sha256, image_b_sha256, fingerprint));",
        )
        .map_err(err)?;
        Ok(NetworkOutputCache { db, path: path.to_path_buf(), read_only: false })
    }

    /// A finished cache opened for reading only, without locks (SQLite's `immutable`), so
    /// that many tasks may read one file on shared storage while none writes it. An output
    /// it lacks is an error ([`ImageOutputs`] computes nothing). [`NetworkOutputCache::merge_from`]
    /// leaves its file in this state.
    pub fn open_read_only(path: &Path) -> Result<Self> {
        if !path.is_file() {
            return Err(Error::Invalid(format!("network-output cache {} does not exist (`mapper merge-caches` writes one)", path.display())));
        }
        // A URI, with the characters that URIs reserve escaped.
        let escaped: String = path.to_string_lossy().chars().map(|c| match c { '%' => "%25".into(), '?' => "%3f".into(), '#' => "%23".into(), c => c.to_string() }).collect();
        let flags = rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY | rusqlite::OpenFlags::SQLITE_OPEN_URI | rusqlite::OpenFlags::SQLITE_OPEN_NO_MUTEX;
        let db = Connection::open_with_flags(format!("file:{escaped}?immutable=1"), flags).map_err(|e| Error::Invalid(format!("cannot open {}: {e}", path.display())))?;
        let cache = NetworkOutputCache { db, path: path.to_path_buf(), read_only: true };
        cache.check_tables("main", path)?;
        Ok(cache)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn is_read_only(&self) -> bool {
        self.read_only
    }

    /// That schema `schema` (the file `file`) has every table of a cache.
    fn check_tables(&self, schema: &str, file: &Path) -> Result<()> {
        for (table, _, _) in TABLES {
            let found = self.db.query_row(&format!("SELECT count(*) FROM {schema}.sqlite_master WHERE type = 'table' AND name = ?1"), [table], |r| r.get::<_, i64>(0));
            match found {
                Ok(n) if n > 0 => {}
                Ok(_) => return Err(Error::Invalid(format!("{} is not a network-output cache (it has no table {table})", file.display()))),
                Err(e) => return Err(Error::Invalid(format!("{} is not a network-output cache ({e})", file.display()))),
            }
        }
        Ok(())
    }

    /// Adds the rows of the cache at `other` that this one lacks (every row is keyed by
    /// content, so a union is the merge), then checkpoints the file and leaves it in
    /// rollback-journal mode, whole in one file, for [`NetworkOutputCache::open_read_only`].
    /// Rows both hold with different values are counted, and this cache's are kept.
    pub fn merge_from(&self, other: &Path) -> Result<MergeCounts> {
        if !other.is_file() {
            return Err(Error::Invalid(format!("{} does not exist", other.display())));
        }
        self.db.execute("ATTACH DATABASE ?1 AS part", [other.to_string_lossy()]).map_err(|e| Error::Invalid(format!("{} is not a network-output cache ({e})", other.display())))?;
        let merged = self.check_tables("part", other).and_then(|()| self.merge_attached());
        let detached = self.db.execute("DETACH DATABASE part", []).map_err(self.err());
        let counts = merged?;
        detached?;
        self.db.execute_batch("PRAGMA wal_checkpoint(TRUNCATE); PRAGMA journal_mode = DELETE;").map_err(self.err())?;
        Ok(counts)
    }

    fn merge_attached(&self) -> Result<MergeCounts> {
        let tx = self.db.unchecked_transaction().map_err(self.err())?;
        let mut counts = MergeCounts::default();
        for (table, key, values) in TABLES {
            let join = key.iter().map(|k| format!("p.{k} = m.{k}")).collect::<Vec<_>>().join(" AND ");
            let differs = values.iter().map(|v| format!("p.{v} IS NOT m.{v}")).collect::<Vec<_>>().join(" OR ");
            let count = |sql: &str| -> Result<usize> { tx.query_row(sql, [], |r| r.get::<_, i64>(0)).map(|n| n as usize).map_err(self.err()) };
            let present = count(&format!("SELECT count(*) FROM part.{table} p JOIN main.{table} m ON {join}"))?;
            let differing = count(&format!("SELECT count(*) FROM part.{table} p JOIN main.{table} m ON {join} WHERE {differs}"))?;
            let columns = key.iter().chain(values.iter()).copied().collect::<Vec<_>>().join(", ");
            let added = tx.execute(&format!("INSERT OR IGNORE INTO main.{table} ({columns}) SELECT {columns} FROM part.{table}"), []).map_err(self.err())?;
            counts.tables.push((table.to_string(), added, present - differing, differing));
        }
        tx.commit().map_err(self.err())?;
        Ok(counts)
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
        let keypoints: Vec<Keypoint> = kp
            .chunks_exact(KEYPOINT_FIELDS)
            .map(|c| Keypoint { x: c[0], y: c[1], scale: c[2], score: c[3], reliability: c[4], repeatability: c[5] })
            .collect();
        let patches = self.get_patches(image_sha256, fingerprint)?;
        if !patches.is_empty() && patches.len() != keypoints.len() * PATCH_LEN * dim {
            return Ok(None);
        }
        Ok(Some(FeatureSet { extractor, dim, keypoints, descriptors, patches }))
    }

    pub fn put_features(&self, image_sha256: &str, fingerprint: &str, set: &FeatureSet) -> Result<()> {
        let kp: Vec<f32> = set.keypoints.iter().flat_map(|k| [k.x, k.y, k.scale, k.score, k.reliability, k.repeatability]).collect();
        self.db
            .execute(
                "INSERT OR REPLACE INTO features VALUES (?1, ?2, ?3, ?4, ?5, ?6)",
                params![image_sha256, fingerprint, set.extractor, set.dim as i64, blob::to_bytes(&kp), blob::to_bytes(&set.descriptors)],
            )
            .map_err(self.err())?;
        if !set.patches.is_empty() {
            self.put_output(image_sha256, &patches_key(fingerprint), &set.patches)?;
        }
        Ok(())
    }

    /// The descriptor patches stored with the features of this fingerprint
    /// ([`FeatureSet::patches`]; empty for none).
    pub fn get_patches(&self, image_sha256: &str, fingerprint: &str) -> Result<Vec<f32>> {
        Ok(self.get_output(image_sha256, &patches_key(fingerprint))?.unwrap_or_default())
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

    /// The matches of one image pair, stored by [`NetworkOutputCache::put_matches`];
    /// `None` for none, or for a row that is not whole matches or names a keypoint beyond
    /// the two sets' sizes `len_a` and `len_b` (recomputed then, never trusted).
    pub fn get_matches(&self, image_a_sha256: &str, image_b_sha256: &str, fingerprint: &str, len_a: usize, len_b: usize) -> Result<Option<Vec<Match>>> {
        let blob: Option<Vec<u8>> = self
            .db
            .query_row(
                "SELECT matches FROM matches WHERE image_a_sha256 = ?1 AND image_b_sha256 = ?2 AND fingerprint = ?3",
                params![image_a_sha256, image_b_sha256, fingerprint],
                |r| r.get(0),
            )
            .optional()
            .map_err(self.err())?;
        let Some(words) = blob.and_then(|b| blob::from_bytes::<u32>(&b)) else { return Ok(None) };
        if !words.len().is_multiple_of(3) {
            return Ok(None);
        }
        let matches: Vec<Match> = words.chunks_exact(3).map(|w| Match { query: w[0], train: w[1], similarity: f32::from_bits(w[2]) }).collect();
        let in_range = matches.iter().all(|m| (m.query as usize) < len_a && (m.train as usize) < len_b);
        Ok(in_range.then_some(matches))
    }

    /// Stores the matches of image pairs, `(image_a_sha256, image_b_sha256, fingerprint,
    /// matches)` each, in one transaction.
    pub fn put_matches(&self, rows: &[(&str, &str, &str, &[Match])]) -> Result<()> {
        let tx = self.db.unchecked_transaction().map_err(self.err())?;
        {
            let mut insert = tx.prepare("INSERT OR REPLACE INTO matches VALUES (?1, ?2, ?3, ?4)").map_err(self.err())?;
            for (a, b, fingerprint, matches) in rows {
                let words: Vec<u32> = matches.iter().flat_map(|m| [m.query, m.train, m.similarity.to_bits()]).collect();
                insert.execute(params![a, b, fingerprint, blob::to_bytes(&words)]).map_err(self.err())?;
            }
        }
        tx.commit().map_err(self.err())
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

    /// `get` from the cache, else `compute` and `put` (an error for a read-only cache:
    /// the output `what` should have been there).
    fn cached<T>(
        &mut self,
        what: &str,
        get: impl FnOnce(&NetworkOutputCache, &str) -> Result<Option<T>>,
        compute: impl FnOnce(&mut Self) -> Result<T>,
        put: impl FnOnce(&NetworkOutputCache, &str, &T) -> Result<()>,
    ) -> Result<T> {
        if let Some(v) = self.cache.map(|(c, sha)| get(c, sha)).transpose()?.flatten() {
            return Ok(v);
        }
        if let Some((c, _)) = self.cache.filter(|(c, _)| c.is_read_only()) {
            return Err(Error::Invalid(format!("the network-output cache {} holds no {what} of this image; describe the image into it first (`mapper describe`)", c.path.display())));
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
        let set = self.cached(&format!("{} features", extractor.name()), |c, sha| c.get_features(sha, &fp), |s| extractor.extract_from(&s.image), |c, sha, set| c.put_features(sha, &fp, set))?;
        self.feature_sets_from_cache += (self.computed == computed_before) as usize;
        Ok(set)
    }

    /// The label of each keypoint of `set` (found by the extractor with this fingerprint).
    pub fn keypoint_labels(&mut self, segmenter: &Segmenter, extractor_fingerprint: &str, set: &FeatureSet) -> Result<Vec<u8>> {
        let key = labels_fingerprint(extractor_fingerprint, segmenter.network());
        self.cached(
            "keypoint labels",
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
            "depth map",
            |c, sha| Ok(c.get_output(sha, &fp)?.and_then(|v| DepthMap::from_f32s(&v))),
            |s| predictor.predict(&s.image),
            |c, sha, m| c.put_output(sha, &fp, &m.to_f32s()),
        )
    }

    pub fn global_descriptor(&mut self, model: &GlobalDescriptorModel) -> Result<Vec<f32>> {
        let fp = model.fingerprint();
        self.cached(
            "global descriptor",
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
        assert_eq!(cache.get_features("abc", "fp").unwrap(), Some(set.clone()));
        assert!(cache.get_features("abc", "other").unwrap().is_none());
        // Descriptor patches are kept beside the features of the sets that have them; a
        // patch blob that does not fit the keypoints is not trusted.
        set.patches = (0..PATCH_LEN * 2).map(|v| v as f32).collect();
        cache.put_features("abc", "fp:patches", &set).unwrap();
        assert_eq!(cache.get_features("abc", "fp:patches").unwrap(), Some(set.clone()));
        assert_eq!(cache.get_patches("abc", "fp:patches").unwrap(), set.patches, "the patches alone, as the map's refinement reads them");
        assert!(cache.get_patches("abc", "fp").unwrap().is_empty());
        cache.put_output("abc", &patches_key("fp:patches"), &[1.0; 3]).unwrap();
        assert!(cache.get_features("abc", "fp:patches").unwrap().is_none());
        cache.put_labels("abc", "fp+seg", &[3, 255]).unwrap();
        assert_eq!(cache.get_labels("abc", "fp+seg").unwrap(), Some(vec![3, 255]));
        assert!(cache.get_output("abc", "depth").unwrap().is_none());
        cache.put_output("abc", "depth", &[2.0, 1.0, 0.5, 0.5, 7.0, 8.0]).unwrap();
        assert_eq!(cache.get_output("abc", "depth").unwrap(), Some(vec![2.0, 1.0, 0.5, 0.5, 7.0, 8.0]));
    }

    #[test]
    fn matches_round_trip_and_a_row_beyond_the_keypoints_is_not_trusted() {
        let dir = tempfile::tempdir().unwrap();
        let cache = NetworkOutputCache::open(&dir.path().join("c.sqlite")).unwrap();
        let matches = vec![Match { query: 0, train: 4, similarity: 0.9 }, Match { query: 2, train: 1, similarity: 0.75 }];
        cache.put_matches(&[("a", "b", "fp", &matches)]).unwrap();
        assert_eq!(cache.get_matches("a", "b", "fp", 3, 5).unwrap(), Some(matches.clone()));
        assert_eq!(cache.get_matches("b", "a", "fp", 5, 3).unwrap(), None, "a pair is keyed in its order");
        assert_eq!(cache.get_matches("a", "b", "fp", 3, 4).unwrap(), None, "train 4 is beyond 4 keypoints");
        assert_eq!(cache.get_matches("a", "b", "other", 3, 5).unwrap(), None);
        let a = matches_fingerprint("x", &MatchOptions { ratio: Some(0.9), min_similarity: None });
        assert_ne!(a, matches_fingerprint("x", &MatchOptions { ratio: None, min_similarity: Some(0.9) }));
    }

    #[test]
    fn caches_written_apart_merge_into_their_union_and_differing_rows_are_counted() {
        let dir = tempfile::tempdir().unwrap();
        let path = |n: &str| dir.path().join(n);
        let mut set = FeatureSet::new("classic", 2);
        set.keypoints.push(Keypoint { x: 1.0, y: 2.0, scale: 1.5, score: 0.5, reliability: 0.9, repeatability: 0.8 });
        set.descriptors = vec![0.6, 0.8];
        let first = NetworkOutputCache::open(&path("first.sqlite")).unwrap();
        first.put_features("img1", "fp", &set).unwrap();
        first.put_labels("img1", "fp+seg", &[3]).unwrap();
        let second = NetworkOutputCache::open(&path("second.sqlite")).unwrap();
        second.put_features("img2", "fp", &set).unwrap();
        second.put_output("img1", "depth", &[1.0]).unwrap();
        second.put_labels("img1", "fp+seg", &[4]).unwrap();
        second.put_matches(&[("img1", "img2", "fp+match", &[Match { query: 0, train: 0, similarity: 1.0 }])]).unwrap();
        drop((first, second));

        let merged = NetworkOutputCache::open(&path("merged.sqlite")).unwrap();
        let counts = merged.merge_from(&path("first.sqlite")).unwrap();
        assert_eq!((counts.added(), counts.differing()), (2, 0));
        let counts = merged.merge_from(&path("second.sqlite")).unwrap();
        assert_eq!((counts.added(), counts.differing()), (3, 1), "{counts:?}");
        assert_eq!(merged.get_labels("img1", "fp+seg").unwrap(), Some(vec![3]), "the earlier row is kept");
        // Merged twice: nothing new.
        let again = merged.merge_from(&path("second.sqlite")).unwrap();
        assert_eq!((again.added(), again.differing()), (0, 1));
        drop(merged);

        // The merged file reads whole without its journal, and a read-only cache refuses
        // to compute what it lacks.
        let read = NetworkOutputCache::open_read_only(&path("merged.sqlite")).unwrap();
        assert_eq!(read.get_features("img2", "fp").unwrap(), Some(set));
        assert!(read.get_matches("img1", "img2", "fp+match", 1, 1).unwrap().is_some());
        let image = crate::features::classic::tests::synthetic_image(160, 120, 5);
        let extractor = crate::features::classic::ClassicExtractor::new(crate::features::ExtractionConfig { max_keypoints: 50, ..Default::default() });
        let err = ImageOutputs::new(&image, Some(&read), Some("img3")).features(&extractor).unwrap_err();
        assert!(err.to_string().contains("holds no classic features of this image"), "{err}");

        // A file that is not a cache is refused by name.
        rusqlite::Connection::open(path("other.sqlite")).unwrap().execute_batch("CREATE TABLE t (x);").unwrap();
        let err = NetworkOutputCache::open(&path("merged.sqlite")).unwrap().merge_from(&path("other.sqlite")).unwrap_err();
        assert!(err.to_string().contains("other.sqlite") && err.to_string().contains("no table features"), "{err}");
        assert!(NetworkOutputCache::open_read_only(&path("missing.sqlite")).is_err());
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
