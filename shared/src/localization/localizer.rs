//! A map and its networks, loaded once, that localize query files: the one type behind
//! `localizer query`, `localizer serve` and the field page it serves.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use super::prior::QueryPrior;
use super::rules::SccVerdict;
use super::{localize, query_camera, LocalizerConfig, MapIndex, QueryDetails, QueryImage, QueryModels, QueryReport, Stage};
use crate::camera::{Camera, IntrinsicsSource};
use crate::geometry::Pose;
use crate::georeference::GpsFix;
use crate::model_runtime::{sha256_hex, ModelCatalog};
use crate::network_cache::NetworkOutputCache;
use crate::{Error, Result};

/// Why a GPS fix cannot place a query on a map.
const NOT_GEOREFERENCED: &str = "the map is not georeferenced (mapper align --geodetic-origin brings it into an east-north-up frame on the Earth)";

/// Everything a query runs with, loaded once.
pub struct Localizer {
    pub map: MapIndex,
    pub models: QueryModels,
    pub config: LocalizerConfig,
    pub disabled: BTreeSet<Stage>,
}

/// What a query hands back besides its report and pose.
#[derive(Clone, Copy, Debug, Default)]
pub struct QueryOutputs<'a> {
    /// Write the SCC and DCV pictures of each query here.
    pub pictures: Option<&'a Path>,
    /// Hand back the SCC picture's lines with each answer ([`Localized::matches`]).
    pub keep_matches: bool,
}

/// One query's outcome.
pub struct Localized {
    pub report: QueryReport,
    pub pose: Option<Pose>,
    /// The SCC picture's lines, when asked for and a candidate was kept.
    pub matches: Option<SccMatches>,
    /// What could not be drawn (the pictures are not the answer, so the query goes on).
    pub notes: Vec<String>,
}

/// A query that could not even be tried: its file is not a whole image, or its
/// intrinsics do not fit it. The tools say it even when quiet and fail once the other
/// queries are done.
pub struct BadInput(pub String);

impl Localizer {
    /// The networks that describe queries against `map` the way it was described
    /// ([`QueryModels::for_map`]), with DCV's depth network unless DCV is switched off.
    pub fn new(map: MapIndex, catalog: Option<&ModelCatalog>, config: LocalizerConfig, disabled: BTreeSet<Stage>, cache: Option<NetworkOutputCache>) -> Result<Localizer> {
        let models = QueryModels::for_map(&map.catalog, catalog, &config, !disabled.contains(&Stage::Dcv), cache)?;
        Ok(Localizer { map, models, config, disabled })
    }

    /// What a front end warns of once loaded: the networks that run in another precision
    /// than the settings ask, for want of a variant in the models directory.
    pub fn precision_warning(&self) -> Option<String> {
        let precision = self.config.network_precision;
        let missing = self.models.missing_variants(precision);
        (!missing.is_empty()).then(|| {
            format!(
                "the models directory has no {} variant of {}: {} run in {} (scripts/quantize_models.py writes variants)",
                precision.as_str(),
                missing.join(", "),
                if missing.len() == 1 { "it" } else { "they" },
                self.models.records.iter().find(|r| missing.contains(&r.name)).map_or("float32", |r| r.precision.as_str())
            )
        })
    }

    /// The prior a GPS fix gives on this map (`geolocation`: the browser's, else the
    /// query photo's EXIF fix), or why it gives none (the map is not georeferenced).
    pub fn fix_prior(&self, fix: GpsFix, geolocation: bool) -> std::result::Result<QueryPrior, String> {
        match self.map.catalog.geodetic_origin() {
            Some(origin) => Ok(QueryPrior::from_fix(fix, &origin, geolocation, &self.config)),
            None => Err(format!("{} {} was not used: {NOT_GEOREFERENCED}", if geolocation { "the geolocation" } else { "its EXIF GPS fix" }, fix.position)),
        }
    }

    /// Localizes the query file `path`, named `name` (`intrinsics` by name, else its
    /// EXIF, else the map's camera of that name, else a default focal), retrieving among
    /// the map images within `prior` when one is given, else within the file's EXIF GPS
    /// fix on a georeferenced map (`use_exif_gps`). An error is a failure of the
    /// machinery (a network, the cache), which ends a command.
    pub fn localize_file(
        &self,
        name: &str,
        path: &Path,
        intrinsics: &BTreeMap<String, Camera>,
        prior: Option<&QueryPrior>,
        outputs: QueryOutputs<'_>,
    ) -> Result<std::result::Result<Localized, BadInput>> {
        let decode_started = std::time::Instant::now();
        let read = std::fs::read(path).map_err(|e| e.to_string()).and_then(|bytes| Ok((crate::image::decode_rgb(&bytes)?, bytes)));
        let decode_ms = decode_started.elapsed().as_secs_f64() * 1e3;
        let (image, bytes) = match read {
            Ok(read) => read,
            Err(why) => return Ok(Err(BadInput(format!("cannot read image {}: {why}", path.display())))),
        };
        let (camera, source) = match query_camera(&self.map.catalog, name, path, image.width(), image.height(), intrinsics) {
            Ok(c) => c,
            Err(e) => return Ok(Err(BadInput(e.to_string()))),
        };
        // The cache key is the file's content, as the mapper's.
        let sha256 = self.models.cache.is_some().then(|| sha256_hex(&bytes));
        let (mut notes, mut prior_note) = (Vec::new(), None);
        // The file's EXIF fix is read only when no prior is given.
        let exif_fix = if prior.is_none() && self.config.use_exif_gps { crate::georeference::exif_gps(path) } else { None };
        let from_exif = match exif_fix.map(|fix| self.fix_prior(fix, false)) {
            Some(Ok(p)) => Some(p),
            Some(Err(why)) => {
                notes.push(format!("{name}: {why}"));
                prior_note = Some(why);
                None
            }
            None => None,
        };
        let query = QueryImage { name, image: &image, sha256, prior: prior.or(from_exif.as_ref()) };
        let given = matches!(source, IntrinsicsSource::File | IntrinsicsSource::Map);
        let (mut report, pose, details) =
            localize(&self.map, &self.models, &self.config, &self.disabled, &query, &camera, given).map_err(|e| e.context(&format!("cannot localize {}", path.display())))?;
        report.timings_ms.insert("decode".into(), decode_ms);
        report.prior_note = prior_note;
        // Decode to pose, without the pictures.
        report.timings_ms.insert("total".into(), decode_started.elapsed().as_secs_f64() * 1e3);
        let mut matches = None;
        if outputs.pictures.is_some() || outputs.keep_matches {
            match SccMatches::of(&self.map, &details) {
                Ok(m) => matches = m,
                Err(e) => notes.push(format!("{name}: no matches picture: {e}")),
            }
        }
        if let Some(dir) = outputs.pictures {
            if let Err(e) = write_pictures(dir, name, &image, &details, matches.as_ref()) {
                notes.push(format!("{name}: no pictures: {e}"));
            }
        }
        if report.focal_source.is_empty() {
            report.focal_source = source.name().to_string();
        }
        Ok(Ok(Localized { report, pose, matches: matches.filter(|_| outputs.keep_matches), notes }))
    }
}

/// At most this many match lines per picture, evenly sampled, so that a person can read it.
const PICTURE_MAX_LINES: usize = 150;

/// What the SCC picture shows (Fig. 2): the query's matches against its best candidate,
/// kept (cyan), kept by the map's calibration where the paper's plain rules would remove
/// them (yellow) and removed (red).
#[derive(Clone, Debug)]
pub struct SccMatches {
    /// The candidate: its name in the map and where its image file is.
    pub database_name: String,
    pub database_path: PathBuf,
    pub lines: Vec<crate::viz::MatchLine>,
}

impl SccMatches {
    /// The lines to draw of a query's best candidate; `None` when no candidate was kept.
    pub fn of(map: &MapIndex, details: &QueryDetails) -> Result<Option<SccMatches>> {
        use crate::viz::{CYAN, RED, YELLOW};
        let Some(best) = details.best_candidate else { return Ok(None) };
        let db_features = map.features.image(best)?;
        let step = (details.best_matches.len() / PICTURE_MAX_LINES).max(1);
        let lines = details
            .best_matches
            .iter()
            .step_by(step)
            .map(|&(qk, dk, x, verdict)| {
                let q = details.features[x].keypoints[qk];
                let d = db_features.features[details.map_extractors[x]].features.keypoints[dk];
                let colour = match verdict {
                    SccVerdict::Keep => CYAN,
                    SccVerdict::KeptByMap => YELLOW,
                    SccVerdict::Dynamic | SccVerdict::LabelMismatch => RED,
                };
                ((q.x, q.y), (d.x, d.y), colour)
            })
            .collect();
        let database_name = map.catalog.images[best].name.clone();
        let database_path = map.catalog.image_paths().remove(&database_name).unwrap_or_else(|| map.catalog.config.images_folder.join(&database_name));
        Ok(Some(SccMatches { database_name, database_path, lines }))
    }

    /// The picture: the query beside the candidate, read from the map's images folder.
    pub fn figure(&self, query: &::image::RgbImage) -> Result<::image::RgbImage> {
        let db_image = crate::image::load_rgb(&self.database_path)
            .map_err(|e| e.context(&format!("the map's image {} is not readable", self.database_path.display())))?;
        Ok(crate::viz::matches_figure(query, &db_image, &self.lines, 480))
    }
}

/// The SCC picture (`NAME_scc.png`) and the depth map beside the inliers coloured by DCV
/// (`NAME_dcv.png`) in `dir`.
fn write_pictures(dir: &Path, name: &str, query: &::image::RgbImage, details: &QueryDetails, matches: Option<&SccMatches>) -> Result<()> {
    use crate::viz::{depth_figure, CYAN, RED};
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let stem = Path::new(name).file_stem().map(|s| s.to_string_lossy().replace('/', "_")).unwrap_or_default();
    let save = |picture: ::image::RgbImage, file: String| {
        let path = dir.join(file);
        picture.save(&path).map_err(|e| Error::Invalid(format!("cannot write {}: {e}", path.display())))
    };
    if let Some(matches) = matches {
        save(matches.figure(query)?, format!("{stem}_scc.png"))?;
    }
    if let Some(depth) = &details.depth {
        let points: Vec<_> = details.dcv.iter().map(|(c, _, ok)| ((c.pixel.0 as f32, c.pixel.1 as f32), if *ok { CYAN } else { RED })).collect();
        save(depth_figure(query, depth, &points, 480), format!("{stem}_dcv.png"))?;
    }
    Ok(())
}
