//! Camera models with COLMAP's names, parameter orders and ids, the intrinsics file
//! format, and focal-length priors from EXIF.
//!
//! Parameters follow COLMAP (principal point in COLMAP's pixel convention, where the
//! top-left corner of the image is (0, 0)). The methods take and return toolkit pixel
//! coordinates (centre of the top-left pixel at (0, 0)); the half-pixel shift between
//! the two lives only here, in [`COLMAP_PIXEL_OFFSET`].

use std::collections::BTreeMap;
use std::path::Path;

use nalgebra::{Vector2, Vector3};
use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// COLMAP pixel coordinate = toolkit pixel coordinate + this.
pub const COLMAP_PIXEL_OFFSET: f64 = 0.5;

/// Default focal length, as a multiple of the longest image side, for images with
/// neither an intrinsics line nor an EXIF focal length (as hloc does).
pub const DEFAULT_FOCAL_FACTOR: f64 = 1.2;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum CameraModel {
    #[serde(rename = "SIMPLE_PINHOLE")]
    SimplePinhole,
    #[serde(rename = "PINHOLE")]
    Pinhole,
    #[serde(rename = "SIMPLE_RADIAL")]
    SimpleRadial,
    #[serde(rename = "RADIAL")]
    Radial,
    #[serde(rename = "OPENCV")]
    OpenCv,
}

impl CameraModel {
    pub const ALL: [CameraModel; 5] =
        [CameraModel::SimplePinhole, CameraModel::Pinhole, CameraModel::SimpleRadial, CameraModel::Radial, CameraModel::OpenCv];

    pub fn name(self) -> &'static str {
        match self {
            CameraModel::SimplePinhole => "SIMPLE_PINHOLE",
            CameraModel::Pinhole => "PINHOLE",
            CameraModel::SimpleRadial => "SIMPLE_RADIAL",
            CameraModel::Radial => "RADIAL",
            CameraModel::OpenCv => "OPENCV",
        }
    }

    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|m| m.name() == name)
    }

    /// COLMAP's model id (as in cameras.bin).
    pub fn colmap_id(self) -> i32 {
        match self {
            CameraModel::SimplePinhole => 0,
            CameraModel::Pinhole => 1,
            CameraModel::SimpleRadial => 2,
            CameraModel::Radial => 3,
            CameraModel::OpenCv => 4,
        }
    }

    pub fn from_colmap_id(id: i32) -> Option<Self> {
        Self::ALL.into_iter().find(|m| m.colmap_id() == id)
    }

    pub fn num_params(self) -> usize {
        match self {
            CameraModel::SimplePinhole => 3,
            CameraModel::Pinhole => 4,
            CameraModel::SimpleRadial => 4,
            CameraModel::Radial => 5,
            CameraModel::OpenCv => 8,
        }
    }
}

/// A camera's projection as plain coefficients. Every model here is COLMAP's OPENCV with
/// some coefficients zero, so one formula serves them all: the same result as a match on
/// the model, but without a branch per point, so that loops over many points (scoring
/// RANSAC hypotheses) vectorise. [`Camera::project`] goes through it too.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Projection {
    pub fx: f64,
    pub fy: f64,
    /// Principal point in COLMAP's pixel convention.
    pub cx: f64,
    pub cy: f64,
    pub k1: f64,
    pub k2: f64,
    pub p1: f64,
    pub p2: f64,
    /// False for the pinhole models, whose distortion is the identity.
    pub distorted: bool,
}

impl Projection {
    /// Distortion of normalised coordinates: radial `1 + k1 r^2 + k2 r^4` and OPENCV's
    /// tangential terms.
    #[inline(always)]
    pub fn distort(&self, u: f64, v: f64) -> (f64, f64) {
        if !self.distorted {
            return (u, v);
        }
        let (u2, v2, uv) = (u * u, v * v, u * v);
        let r2 = u2 + v2;
        let radial = 1.0 + self.k1 * r2 + self.k2 * r2 * r2;
        (u * radial + 2.0 * self.p1 * uv + self.p2 * (r2 + 2.0 * u2), v * radial + 2.0 * self.p2 * uv + self.p1 * (r2 + 2.0 * v2))
    }

    /// Toolkit pixel coordinates of the camera-frame point (x, y, z), which must be in
    /// front of the camera (`z > 0`; the caller checks).
    #[inline(always)]
    pub fn pixel(&self, x: f64, y: f64, z: f64) -> (f64, f64) {
        let (u, v) = self.distort(x / z, y / z);
        (self.fx * u + self.cx - COLMAP_PIXEL_OFFSET, self.fy * v + self.cy - COLMAP_PIXEL_OFFSET)
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Camera {
    pub model: CameraModel,
    pub width: u32,
    pub height: u32,
    pub params: Vec<f64>,
}

impl Camera {
    pub fn new(model: CameraModel, width: u32, height: u32, params: Vec<f64>) -> Result<Self> {
        if params.len() != model.num_params() {
            return Err(Error::Invalid(format!("{} takes {} parameters, got {}", model.name(), model.num_params(), params.len())));
        }
        if params.iter().any(|p| !p.is_finite()) {
            return Err(Error::Invalid("camera parameters must be finite".into()));
        }
        Ok(Camera { model, width, height, params })
    }

    /// A SIMPLE_RADIAL camera with focal `focal` and the principal point at the centre.
    pub fn simple_radial(width: u32, height: u32, focal: f64) -> Self {
        Camera { model: CameraModel::SimpleRadial, width, height, params: vec![focal, width as f64 / 2.0, height as f64 / 2.0, 0.0] }
    }

    /// (fx, fy, cx, cy) in COLMAP pixel convention.
    pub fn focal_and_centre(&self) -> (f64, f64, f64, f64) {
        let p = &self.params;
        match self.model {
            CameraModel::SimplePinhole | CameraModel::SimpleRadial | CameraModel::Radial => (p[0], p[0], p[1], p[2]),
            CameraModel::Pinhole | CameraModel::OpenCv => (p[0], p[1], p[2], p[3]),
        }
    }

    pub fn mean_focal(&self) -> f64 {
        let (fx, fy, _, _) = self.focal_and_centre();
        0.5 * (fx + fy)
    }

    /// The camera's projection as plain coefficients (see [`Projection`]).
    pub fn projection(&self) -> Projection {
        let (fx, fy, cx, cy) = self.focal_and_centre();
        let p = &self.params;
        let (k1, k2, p1, p2) = match self.model {
            CameraModel::SimplePinhole | CameraModel::Pinhole => (0.0, 0.0, 0.0, 0.0),
            CameraModel::SimpleRadial => (p[3], 0.0, 0.0, 0.0),
            CameraModel::Radial => (p[3], p[4], 0.0, 0.0),
            CameraModel::OpenCv => (p[4], p[5], p[6], p[7]),
        };
        let distorted = !matches!(self.model, CameraModel::SimplePinhole | CameraModel::Pinhole);
        Projection { fx, fy, cx, cy, k1, k2, p1, p2, distorted }
    }

    /// Projects a point in camera coordinates to toolkit pixel coordinates; `None` behind the camera.
    pub fn project(&self, p: &Vector3<f64>) -> Option<Vector2<f64>> {
        if p.z <= 1e-12 {
            return None;
        }
        let (x, y) = self.projection().pixel(p.x, p.y, p.z);
        Some(Vector2::new(x, y))
    }

    /// Normalised, undistorted image coordinates (x/z, y/z) of a toolkit pixel.
    pub fn unproject(&self, x: f64, y: f64) -> Vector2<f64> {
        let (fx, fy, cx, cy) = self.focal_and_centre();
        let (du, dv) = ((x + COLMAP_PIXEL_OFFSET - cx) / fx, (y + COLMAP_PIXEL_OFFSET - cy) / fy);
        if matches!(self.model, CameraModel::SimplePinhole | CameraModel::Pinhole) {
            return Vector2::new(du, dv);
        }
        let projection = self.projection();
        // Fixed-point iteration on the distortion, as COLMAP does; converges for sane lenses.
        let (mut u, mut v) = (du, dv);
        for _ in 0..100 {
            let (ddu, ddv) = projection.distort(u, v);
            let (nu, nv) = (u + du - ddu, v + dv - ddv);
            let step = (nu - u).abs() + (nv - v).abs();
            u = nu;
            v = nv;
            if step < 1e-12 {
                break;
            }
        }
        Vector2::new(u, v)
    }

    /// The same camera with its focal length(s) multiplied by `factor`.
    pub fn with_focal_scale(&self, factor: f64) -> Camera {
        let mut c = self.clone();
        match self.model {
            CameraModel::SimplePinhole | CameraModel::SimpleRadial | CameraModel::Radial => c.params[0] *= factor,
            CameraModel::Pinhole | CameraModel::OpenCv => {
                c.params[0] *= factor;
                c.params[1] *= factor;
            }
        }
        c
    }

    /// The same camera with its first radial coefficient set to `k1` (SIMPLE_RADIAL,
    /// RADIAL, OPENCV); `None` for the pinhole models, which have none.
    pub fn with_radial_k1(&self, k1: f64) -> Option<Camera> {
        let index = match self.model {
            CameraModel::SimplePinhole | CameraModel::Pinhole => return None,
            CameraModel::SimpleRadial | CameraModel::Radial => 3,
            CameraModel::OpenCv => 4,
        };
        let mut c = self.clone();
        c.params[index] = k1;
        Some(c)
    }

    /// The first radial coefficient (0 for the pinhole models).
    pub fn radial_k1(&self) -> f64 {
        self.projection().k1
    }

    /// True when the camera is for an image of exactly this size.
    pub fn fits_image(&self, width: u32, height: u32) -> bool {
        self.width == width && self.height == height
    }
}

/// Where an image's camera came from (reported to users).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum IntrinsicsSource {
    /// A line of the intrinsics file given by the user, used as given.
    File,
    /// The EXIF 35 mm focal length, a guess that SfM or the localizer refines.
    Exif,
    /// 1.2 x the longest side, a guess that SfM or the localizer refines.
    Default,
    /// (Queries only) the map's calibration of the camera the EXIF names.
    Map,
}

impl IntrinsicsSource {
    pub const ALL: [IntrinsicsSource; 4] = [IntrinsicsSource::File, IntrinsicsSource::Exif, IntrinsicsSource::Default, IntrinsicsSource::Map];

    /// The name in reports and bundles (as serialised).
    pub fn name(self) -> &'static str {
        match self {
            IntrinsicsSource::File => "file",
            IntrinsicsSource::Exif => "exif",
            IntrinsicsSource::Default => "default",
            IntrinsicsSource::Map => "map",
        }
    }

    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|s| s.name() == name)
    }
}

/// Parses an intrinsics file: one line per image, `name MODEL width height params...`;
/// `#` starts a comment.
pub fn read_intrinsics(path: &Path) -> Result<BTreeMap<String, Camera>> {
    let mut out = BTreeMap::new();
    for (lineno, fields) in crate::files::read_records(path)? {
        let bad = |why: String| Error::Invalid(format!("{}:{lineno}: {why} (expected `name MODEL width height params...`)", path.display()));
        if fields.is_empty() {
            return Err(bad("too few fields".into()));
        }
        let camera = parse_camera(&fields[1..]).map_err(bad)?;
        out.insert(fields[0].clone(), camera);
    }
    Ok(out)
}

/// A camera from the fields `MODEL width height params...` (an intrinsics line without
/// its name); the reason when they do not make one.
pub fn parse_camera(fields: &[String]) -> std::result::Result<Camera, String> {
    if fields.len() < 4 {
        return Err("too few fields".into());
    }
    let model = CameraModel::from_name(&fields[0]).ok_or_else(|| format!("unknown camera model '{}'; use one of SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV", fields[0]))?;
    let width: u32 = fields[1].parse().map_err(|_| format!("width '{}' is not a number", fields[1]))?;
    let height: u32 = fields[2].parse().map_err(|_| format!("height '{}' is not a number", fields[2]))?;
    let params: Vec<f64> = fields[3..].iter().map(|f| f.parse::<f64>().map_err(|_| format!("parameter '{f}' is not a number"))).collect::<std::result::Result<_, _>>()?;
    Camera::new(model, width, height, params).map_err(|e| e.to_string())
}

/// Writes cameras in the intrinsics file format.
pub fn format_intrinsics_line(name: &str, c: &Camera) -> String {
    let params: Vec<String> = c.params.iter().map(|p| format!("{p}")).collect();
    format!("{name} {} {} {} {}", c.model.name(), c.width, c.height, params.join(" "))
}

pub(crate) fn read_exif(path: &Path) -> Option<exif::Exif> {
    let file = std::fs::File::open(path).ok()?;
    exif::Reader::new().read_from_container(&mut std::io::BufReader::new(file)).ok()
}

/// Focal length in pixels from EXIF (35 mm equivalent focal length), for an image whose
/// oriented size is `width` x `height`.
pub fn exif_focal_px(path: &Path, width: u32, height: u32) -> Option<f64> {
    let exif = read_exif(path)?;
    let f35 = exif.get_field(exif::Tag::FocalLengthIn35mmFilm, exif::In::PRIMARY)?.value.get_uint(0)? as f64;
    // A 35 mm frame is 36 mm wide: the longest side spans 36 mm at this focal.
    (f35 > 0.0).then(|| f35 / 36.0 * width.max(height) as f64)
}

/// The camera an image was taken with, as its EXIF names it: make, model, focal length
/// and image size (`Canon|Canon EOS 5D|24/1|1536x1024`). Two images with the same key
/// share a calibration. `None` without a make and model.
pub fn exif_camera_key(path: &Path, width: u32, height: u32) -> Option<String> {
    let exif = read_exif(path)?;
    let text = |tag| exif.get_field(tag, exif::In::PRIMARY).map(|f| f.display_value().to_string().trim_matches('"').trim().to_string());
    let (make, model) = (text(exif::Tag::Make)?, text(exif::Tag::Model)?);
    let focal = text(exif::Tag::FocalLength).unwrap_or_default();
    (!make.is_empty() || !model.is_empty()).then(|| format!("{make}|{model}|{focal}|{width}x{height}"))
}

/// The camera for an image: from the intrinsics file when it has a line (checked against
/// the image size), else a SIMPLE_RADIAL with the EXIF focal, else the default focal.
pub fn camera_for_image(
    name: &str,
    path: &Path,
    width: u32,
    height: u32,
    intrinsics: &BTreeMap<String, Camera>,
) -> Result<(Camera, IntrinsicsSource)> {
    if let Some(c) = intrinsics.get(name) {
        if !c.fits_image(width, height) {
            return Err(Error::Invalid(format!(
                "intrinsics for {name} are for a {}x{} image but {} is {width}x{height}; fix the intrinsics line or the image",
                c.width,
                c.height,
                path.display()
            )));
        }
        return Ok((c.clone(), IntrinsicsSource::File));
    }
    if let Some(f) = exif_focal_px(path, width, height) {
        return Ok((Camera::simple_radial(width, height, f), IntrinsicsSource::Exif));
    }
    Ok((Camera::simple_radial(width, height, DEFAULT_FOCAL_FACTOR * width.max(height) as f64), IntrinsicsSource::Default))
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    #[test]
    fn project_and_unproject_round_trip_for_every_model() {
        let cams = [
            Camera::new(CameraModel::SimplePinhole, 640, 480, vec![500.0, 320.0, 240.0]).unwrap(),
            Camera::new(CameraModel::Pinhole, 640, 480, vec![500.0, 520.0, 310.0, 250.0]).unwrap(),
            Camera::new(CameraModel::SimpleRadial, 640, 480, vec![500.0, 320.0, 240.0, -0.08]).unwrap(),
            Camera::new(CameraModel::Radial, 640, 480, vec![500.0, 320.0, 240.0, -0.05, 0.01]).unwrap(),
            Camera::new(CameraModel::OpenCv, 640, 480, vec![500.0, 505.0, 320.0, 240.0, -0.1, 0.02, 0.001, -0.002]).unwrap(),
        ];
        for c in &cams {
            for p in [Vector3::new(0.3, -0.2, 2.0), Vector3::new(-0.5, 0.4, 1.5), Vector3::new(0.0, 0.0, 3.0)] {
                let px = c.project(&p).unwrap();
                let n = c.unproject(px.x, px.y);
                assert!((n.x - p.x / p.z).abs() < 1e-9 && (n.y - p.y / p.z).abs() < 1e-9, "{:?}", c.model);
            }
            assert!(c.project(&Vector3::new(0.0, 0.0, -1.0)).is_none());
        }
        // The principal point projects to the toolkit pixel half a pixel up-left of cx, cy.
        let px = cams[0].project(&Vector3::new(0.0, 0.0, 1.0)).unwrap();
        assert_eq!((px.x, px.y), (319.5, 239.5));
    }

    #[test]
    fn intrinsics_file_parses_and_reports_bad_lines() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("intrinsics.txt");
        std::fs::write(&p, "# comment\na.jpg PINHOLE 640 480 500 500 320 240\nb.jpg OPENCV 800 600 1 2 3 4 5 6 7 8\n").unwrap();
        let m = read_intrinsics(&p).unwrap();
        assert_eq!(m["a.jpg"].model, CameraModel::Pinhole);
        assert_eq!(m["b.jpg"].params.len(), 8);
        assert_eq!(format_intrinsics_line("a.jpg", &m["a.jpg"]), "a.jpg PINHOLE 640 480 500 500 320 240");
        std::fs::write(&p, "a.jpg FISHEYE 640 480 500 320 240\n").unwrap();
        let e = read_intrinsics(&p).unwrap_err().to_string();
        assert!(e.contains("intrinsics.txt:1") && e.contains("FISHEYE"), "{e}");
        std::fs::write(&p, "a.jpg PINHOLE 640 480 500 320 240\n").unwrap();
        assert!(read_intrinsics(&p).unwrap_err().to_string().contains("takes 4 parameters"));
        let m: BTreeMap<String, Camera> = [("x.jpg".to_string(), Camera::simple_radial(100, 50, 80.0))].into();
        let e = camera_for_image("x.jpg", Path::new("x.jpg"), 200, 100, &m).unwrap_err().to_string();
        assert!(e.contains("100x50") && e.contains("200x100"), "{e}");
    }

    /// A `width` x `height` JPEG whose EXIF names a camera (make, model, focal length), as
    /// a phone or a survey camera writes it.
    pub(crate) fn jpeg_with_exif(path: &Path, width: u32, height: u32, make: &str, model: &str, focal_mm: u32) {
        use exif::{Field, In, Rational, Tag, Value};
        let fields = [
            Field { tag: Tag::Make, ifd_num: In::PRIMARY, value: Value::Ascii(vec![make.as_bytes().to_vec()]) },
            Field { tag: Tag::Model, ifd_num: In::PRIMARY, value: Value::Ascii(vec![model.as_bytes().to_vec()]) },
            Field { tag: Tag::FocalLength, ifd_num: In::PRIMARY, value: Value::Rational(vec![Rational { num: focal_mm, denom: 1 }]) },
        ];
        jpeg_with_exif_fields(path, width, height, &fields);
    }

    /// A `width` x `height` JPEG with these EXIF fields (kamadak-exif's writer).
    pub(crate) fn jpeg_with_exif_fields(path: &Path, width: u32, height: u32, fields: &[exif::Field]) {
        use exif::experimental::Writer;
        let mut writer = Writer::new();
        fields.iter().for_each(|f| writer.push_field(f));
        let mut tiff = std::io::Cursor::new(Vec::new());
        writer.write(&mut tiff, false).unwrap();
        let mut jpeg = Vec::new();
        ::image::RgbImage::from_pixel(width, height, ::image::Rgb([90, 120, 150])).write_to(&mut std::io::Cursor::new(&mut jpeg), ::image::ImageFormat::Jpeg).unwrap();
        // An APP1 segment with the EXIF, right after the start-of-image marker.
        let payload: Vec<u8> = b"Exif\0\0".iter().copied().chain(tiff.into_inner()).collect();
        let mut out = jpeg[..2].to_vec();
        out.extend([0xFF, 0xE1]);
        out.extend(((payload.len() + 2) as u16).to_be_bytes());
        out.extend(payload);
        out.extend(&jpeg[2..]);
        std::fs::write(path, out).unwrap();
    }

    #[test]
    fn the_exif_names_the_camera_with_its_size() {
        let dir = tempfile::tempdir().unwrap();
        let (a, b, c) = (dir.path().join("a.jpg"), dir.path().join("b.jpg"), dir.path().join("c.jpg"));
        jpeg_with_exif(&a, 64, 48, "Survey", "S1", 24);
        jpeg_with_exif(&b, 64, 48, "Survey", "S1", 35);
        let key = exif_camera_key(&a, 64, 48).expect("a key");
        assert!(key.contains("Survey") && key.contains("S1") && key.ends_with("64x48"), "{key}");
        assert_ne!(exif_camera_key(&b, 64, 48), Some(key.clone()), "another focal is another calibration");
        assert_ne!(exif_camera_key(&a, 48, 64), Some(key), "another size too");
        std::fs::write(&c, b"no exif").unwrap();
        assert_eq!(exif_camera_key(&c, 64, 48), None);
    }
}
