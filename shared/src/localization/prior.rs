//! Where a query was taken, when something says so: a region given in the map's frame
//! (`--near`), the photo's EXIF GPS fix, or a phone's geolocation. A fix is used only on
//! a georeferenced map (`MapCatalog::geodetic_origin`), where it becomes a horizontal
//! region around the fix in the map's east-north-up frame; retrieval then ranks only the
//! map images whose camera lies within it.

use serde::Serialize;

use super::LocalizerConfig;
use crate::georeference::{GeodeticPoint, GpsFix};
use crate::retrieval::PositionPrior;

/// What said where the query was taken.
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(rename_all = "snake_case", tag = "kind", content = "fix")]
pub enum PriorSource {
    /// A region given in the map's frame (`--near`, the field `near`).
    Given,
    /// The query file's EXIF GPS fix.
    ExifGps(GpsFix),
    /// The geolocation the browser sent with the query.
    Geolocation(GpsFix),
}

impl PriorSource {
    pub fn name(&self) -> &'static str {
        match self {
            PriorSource::Given => "given",
            PriorSource::ExifGps(_) => "exif_gps",
            PriorSource::Geolocation(_) => "geolocation",
        }
    }
}

/// A position prior with what it came from.
#[derive(Clone, Debug, PartialEq)]
pub struct QueryPrior {
    pub region: PositionPrior,
    pub source: PriorSource,
}

impl QueryPrior {
    pub fn given(region: PositionPrior) -> Self {
        QueryPrior { region, source: PriorSource::Given }
    }

    /// The region a GPS fix allows on a map georeferenced at `origin`: horizontal (a
    /// phone's altitude is the least certain of its coordinates), centred on the fix, of
    /// radius `gps_prior_radius` or three times the error the fix reports, whichever is
    /// larger (a reported accuracy is about one standard deviation).
    pub fn from_fix(fix: GpsFix, origin: &GeodeticPoint, geolocation: bool, config: &LocalizerConfig) -> Self {
        let [x, y, _] = fix.position.enu_from(origin);
        let radius = fix.horizontal_error_m.map_or(config.gps_prior_radius, |e| config.gps_prior_radius.max(3.0 * e));
        let region = PositionPrior { centre: [x, y, 0.0], radius, horizontal: true };
        QueryPrior { region, source: if geolocation { PriorSource::Geolocation(fix) } else { PriorSource::ExifGps(fix) } }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_fix_becomes_a_horizontal_region_at_least_the_configured_radius() {
        let origin: GeodeticPoint = "48.8867,2.3431,130".parse().unwrap();
        let config = LocalizerConfig::default();
        let at = GeodeticPoint::from_enu([40.0, 70.0, -3.0], &origin);
        let precise = QueryPrior::from_fix(GpsFix { position: at, has_altitude: true, horizontal_error_m: Some(2.0) }, &origin, false, &config);
        assert!(precise.region.horizontal && (precise.region.centre[0] - 40.0).abs() < 1e-6 && (precise.region.centre[1] - 70.0).abs() < 1e-6);
        assert_eq!(precise.region.radius, config.gps_prior_radius);
        assert_eq!(precise.source.name(), "exif_gps");
        let rough = QueryPrior::from_fix(GpsFix { position: at, has_altitude: false, horizontal_error_m: Some(25.0) }, &origin, true, &config);
        assert_eq!(rough.region.radius, 75.0);
        assert_eq!(rough.source.name(), "geolocation");
        assert!(rough.region.contains([40.0 + 74.0, 70.0, 500.0]) && !rough.region.contains([40.0, 70.0 + 76.0, 0.0]));
    }
}
