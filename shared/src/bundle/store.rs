//! The per-image rows of an opened map, read when a query asks for them: an image's
//! keypoints, descriptors and labels, and the 3D points its keypoints carry. Each read
//! is checked like a whole bundle's rows are ([`super::validate`]) and kept in a cache
//! of recently used images, bounded in bytes, that every query of the process shares.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use rusqlite::Connection;

use super::read::Reader;
use super::validate::{validate_image_features, validate_point};
use super::{ExtractorRecord, ImageFeatures, MapCatalog, MapPoint};
use crate::{Error, Result};

/// How many bytes of decoded image data a store keeps by default: a few dozen images of
/// two extractors at 4,096 keypoints, several queries' candidates.
pub const DEFAULT_CACHE_BYTES: usize = 256 << 20;

/// A map opened for queries ([`MapCatalog::open`]).
pub struct OpenedMap {
    pub catalog: MapCatalog,
    pub features: FeatureStore,
    /// Median camera-to-point distance ([`super::MapBundle::scene_scale`]).
    pub scene_scale: f64,
    /// The row count of every table when the bundle was written.
    pub table_rows: BTreeMap<String, usize>,
}

/// One map image's features (one set per extractor) with the 3D points they carry.
#[derive(Debug, PartialEq)]
pub struct ImageData {
    pub features: Vec<ImageFeatures>,
    points: HashMap<i64, MapPoint>,
}

impl ImageData {
    /// The 3D point `id` carried by one of this image's keypoints.
    pub fn point(&self, id: i64) -> Option<&MapPoint> {
        self.points.get(&id)
    }

    /// Bytes held, roughly: what the cache counts.
    fn bytes(&self) -> usize {
        let per_set: usize = self.features.iter().map(|f| f.features.keypoints.len() * (std::mem::size_of::<crate::features::Keypoint>() + 9) + f.features.descriptors.len() * 4).sum();
        per_set + self.points.len() * (std::mem::size_of::<MapPoint>() + 16)
    }
}

/// Recently used images, the least recently used dropped first when over the budget.
struct ImageCache {
    images: HashMap<usize, (Arc<ImageData>, u64)>,
    bytes: usize,
    budget: usize,
    clock: u64,
}

impl ImageCache {
    fn get(&mut self, image: usize) -> Option<Arc<ImageData>> {
        self.clock += 1;
        let clock = self.clock;
        self.images.get_mut(&image).map(|(data, used)| {
            *used = clock;
            data.clone()
        })
    }

    fn insert(&mut self, image: usize, data: Arc<ImageData>) {
        self.clock += 1;
        self.bytes += data.bytes();
        if let Some((old, _)) = self.images.insert(image, (data, self.clock)) {
            self.bytes -= old.bytes();
        }
        while self.bytes > self.budget && self.images.len() > 1 {
            let Some((&oldest, _)) = self.images.iter().filter(|(&i, _)| i != image).min_by_key(|(_, (_, used))| *used) else { break };
            if let Some((old, _)) = self.images.remove(&oldest) {
                self.bytes -= old.bytes();
            }
        }
    }
}

/// The per-image rows of one bundle file.
pub struct FeatureStore {
    path: PathBuf,
    db: Mutex<Connection>,
    cache: Mutex<ImageCache>,
    /// What the rows are checked against: the catalog's extractors, its number of
    /// labels, the points table's rows.
    extractors: Vec<ExtractorRecord>,
    labels: usize,
    points: usize,
}

impl FeatureStore {
    pub(super) fn new(db: Connection, path: &Path, catalog: &MapCatalog, table_rows: &BTreeMap<String, usize>) -> Self {
        FeatureStore {
            path: path.to_path_buf(),
            db: Mutex::new(db),
            cache: Mutex::new(ImageCache { images: HashMap::new(), bytes: 0, budget: DEFAULT_CACHE_BYTES, clock: 0 }),
            extractors: catalog.extractors.clone(),
            labels: catalog.labels.names.len(),
            points: table_rows.get("points3d").copied().unwrap_or(0),
        }
    }

    /// Keeps at most `bytes` of decoded images (at least the last one read).
    pub fn set_cache_budget(&self, bytes: usize) {
        if let Ok(mut cache) = self.cache.lock() {
            cache.budget = bytes;
        }
    }

    /// Images and bytes in the cache now.
    pub fn cached(&self) -> (usize, usize) {
        self.cache.lock().map(|c| (c.images.len(), c.bytes)).unwrap_or_default()
    }

    /// The features of map image `image`, with their points, from the cache or the file.
    pub fn image(&self, image: usize) -> Result<Arc<ImageData>> {
        if let Some(data) = self.cache.lock().map_err(|_| self.poisoned())?.get(image) {
            return Ok(data);
        }
        let data = Arc::new(self.read(image)?);
        self.cache.lock().map_err(|_| self.poisoned())?.insert(image, data.clone());
        Ok(data)
    }

    /// The error for a lock that a query panicked while holding.
    fn poisoned(&self) -> Error {
        Error::Invalid(format!("map bundle {}: a query failed while reading it", self.path.display()))
    }

    /// Reads and checks one image's rows.
    fn read(&self, image: usize) -> Result<ImageData> {
        let mut db = self.db.lock().map_err(|_| self.poisoned())?;
        // One read transaction for the image's rows: SQLite then takes its file lock and
        // checks the file once, not once per point looked up.
        let tx = db.transaction().map_err(|e| Error::Bundle { path: self.path.clone(), place: format!("image {image}"), reason: e.to_string() })?;
        let reader = Reader { db: &tx, path: &self.path };
        let features = reader.image_features(image, &self.extractors)?;
        validate_image_features(image, &features, self.extractors.len(), self.labels, self.points).map_err(|(place, reason)| reader.damaged(place, reason))?;
        let mut points = HashMap::new();
        for (x, set) in features.iter().enumerate() {
            for (k, &id) in set.point_ids.iter().enumerate().filter(|(_, &id)| id >= 0) {
                if points.contains_key(&id) {
                    continue;
                }
                let point = reader.point(id, &|| format!("keypoint {k} of image {image}, extractor {x}"))?;
                validate_point(id as usize, &point, self.labels).map_err(|(place, reason)| reader.damaged(place, reason))?;
                points.insert(id, point);
            }
        }
        Ok(ImageData { features, points })
    }
}

impl FeatureStore {
    /// The global descriptors of the images `rows`, each checked to hold `dim` values:
    /// what a map opened with its retrieval codes reads for a query's shortlist.
    pub fn global_descriptors(&self, rows: &[usize], dim: usize) -> Result<Vec<(usize, Vec<f32>)>> {
        let mut db = self.db.lock().map_err(|_| self.poisoned())?;
        let tx = db.transaction().map_err(|e| Error::Bundle { path: self.path.clone(), place: "table global_descriptors".into(), reason: e.to_string() })?;
        let reader = Reader { db: &tx, path: &self.path };
        rows.iter().map(|&image| Ok((image, reader.global_descriptor(image, dim)?))).collect()
    }

    /// At most `max` of the map's 3D points, evenly spread over their ids (every k-th),
    /// each checked as a query's reads are: a thinned point cloud to draw the map with.
    /// One indexed lookup per point, so the cost is that of `max` points whatever the
    /// map's size.
    pub fn sample_points(&self, max: usize) -> Result<Vec<MapPoint>> {
        let step = self.points.div_ceil(max.max(1)).max(1);
        let mut db = self.db.lock().map_err(|_| self.poisoned())?;
        let tx = db.transaction().map_err(|e| Error::Bundle { path: self.path.clone(), place: "table points3d".into(), reason: e.to_string() })?;
        let reader = Reader { db: &tx, path: &self.path };
        (0..self.points)
            .step_by(step)
            .map(|id| {
                let point = reader.point(id as i64, &|| "the map's point count".to_string())?;
                validate_point(id, &point, self.labels).map_err(|(place, reason)| reader.damaged(place, reason))?;
                Ok(point)
            })
            .collect()
    }
}

/// What `mapper inspect` reports of the bulk tables, aggregated in SQLite (one pass over
/// the points and keypoints tables, nothing held).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct BulkStatistics {
    /// Points by label (the label id, [`crate::semantics::UNLABELED`] for none).
    pub points_per_label: BTreeMap<u8, usize>,
    pub reprojection_error_sum: f64,
    /// Keypoints over every image, per extractor (in the catalog's order).
    pub keypoints_per_extractor: Vec<usize>,
}

impl FeatureStore {
    pub fn statistics(&self) -> Result<BulkStatistics> {
        let db = self.db.lock().map_err(|_| self.poisoned())?;
        let reader = Reader { db: &db, path: &self.path };
        let mut out = BulkStatistics { keypoints_per_extractor: vec![0; self.extractors.len()], ..Default::default() };
        reader.for_each_row("points3d", "SELECT label, COUNT(*), TOTAL(reprojection_error) FROM points3d GROUP BY label", |row| {
            let place = || "table points3d".to_string();
            let (label, n, sum): (u8, i64, f64) = (reader.get(row, 0, &place)?, reader.get(row, 1, &place)?, reader.get(row, 2, &place)?);
            out.points_per_label.insert(label, n as usize);
            out.reprojection_error_sum += sum;
            Ok(())
        })?;
        reader.for_each_row("keypoints", "SELECT extractor_id, TOTAL(count) FROM keypoints GROUP BY extractor_id", |row| {
            let place = || "table keypoints".to_string();
            let (x, n): (i64, f64) = (reader.get(row, 0, &place)?, reader.get(row, 1, &place)?);
            let slot = usize::try_from(x).ok().and_then(|x| out.keypoints_per_extractor.get_mut(x)).ok_or_else(|| reader.damaged(format!("table keypoints, extractor {x}"), "no such extractor"))?;
            *slot = n as usize;
            Ok(())
        })?;
        Ok(out)
    }
}

impl MapCatalog {
    /// Opens a bundle for queries: reads and checks its catalog, and hands back a store
    /// that reads each image's features when they are asked for, in time and memory
    /// that do not grow with the map's other images.
    pub fn open(path: &Path) -> Result<OpenedMap> {
        Self::open_with(path, super::Retrieval::Exact)
    }

    /// [`MapCatalog::open`], holding the global descriptors or their codes as `retrieval` says.
    pub fn open_with(path: &Path, retrieval: super::Retrieval) -> Result<OpenedMap> {
        let db = Reader::connect(path)?;
        let reader = Reader { db: &db, path };
        let (catalog, table_rows, recorded_scale) = reader.catalog(retrieval)?;
        let scene_scale = match recorded_scale {
            Some(s) => s,
            None => reader.sampled_scene_scale(&catalog, table_rows.get("observations").copied().unwrap_or(0))?,
        };
        let features = FeatureStore::new(db, path, &catalog, &table_rows);
        Ok(OpenedMap { catalog, features, scene_scale, table_rows })
    }
}
