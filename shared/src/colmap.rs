//! COLMAP models: the binary format (`cameras.bin`, `images.bin`, `points3D.bin`) read in
//! Rust, and the text format written, so that a map can come from or go to COLMAP.
//! Coordinates are kept in COLMAP's pixel convention here; callers convert with
//! [`crate::camera::COLMAP_PIXEL_OFFSET`].

use std::collections::BTreeMap;
use std::io::{BufReader, Read};
use std::path::Path;

use nalgebra::Vector3;

use crate::camera::{Camera, CameraModel};
use crate::geometry::Pose;
use crate::{Error, Result};

/// COLMAP's marker for a 2D point without a 3D point.
pub const INVALID_POINT3D_ID: u64 = u64::MAX;

#[derive(Clone, Debug, PartialEq)]
pub struct ColmapImage {
    pub name: String,
    pub camera_id: u32,
    pub pose: Pose,
    /// (x, y, point3D id or INVALID_POINT3D_ID), COLMAP pixel convention.
    pub points2d: Vec<(f64, f64, u64)>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct ColmapPoint {
    pub xyz: Vector3<f64>,
    pub rgb: [u8; 3],
    pub error: f64,
    /// (image id, index of the 2D point in that image).
    pub track: Vec<(u32, u32)>,
}

#[derive(Clone, Debug, Default, PartialEq)]
pub struct ColmapModel {
    pub cameras: BTreeMap<u32, Camera>,
    pub images: BTreeMap<u32, ColmapImage>,
    pub points: BTreeMap<u64, ColmapPoint>,
}

struct Bin<R: Read> {
    r: R,
    path: std::path::PathBuf,
}

impl<R: Read> Bin<R> {
    fn bytes<const N: usize>(&mut self) -> Result<[u8; N]> {
        let mut b = [0u8; N];
        self.r.read_exact(&mut b).map_err(|e| Error::Invalid(format!("{}: truncated or unreadable COLMAP file ({e})", self.path.display())))?;
        Ok(b)
    }
    fn u8(&mut self) -> Result<u8> {
        Ok(self.bytes::<1>()?[0])
    }
    fn u32(&mut self) -> Result<u32> {
        Ok(u32::from_le_bytes(self.bytes()?))
    }
    fn i32(&mut self) -> Result<i32> {
        Ok(i32::from_le_bytes(self.bytes()?))
    }
    fn u64(&mut self) -> Result<u64> {
        Ok(u64::from_le_bytes(self.bytes()?))
    }
    fn f64(&mut self) -> Result<f64> {
        Ok(f64::from_le_bytes(self.bytes()?))
    }
    fn name(&mut self) -> Result<String> {
        let mut v = Vec::new();
        loop {
            match self.u8()? {
                0 => break,
                c => v.push(c),
            }
            if v.len() > 4096 {
                return Err(Error::Invalid(format!("{}: image name is not terminated", self.path.display())));
            }
        }
        String::from_utf8(v).map_err(|_| Error::Invalid(format!("{}: image name is not UTF-8", self.path.display())))
    }
    /// A count read from the file, refused when larger than any sane model.
    fn count(&mut self, limit: u64) -> Result<usize> {
        let n = self.u64()?;
        if n > limit {
            return Err(Error::Invalid(format!("{}: implausible count {n}; not a COLMAP binary model?", self.path.display())));
        }
        Ok(n as usize)
    }
}

fn open(dir: &Path, file: &str) -> Result<Bin<BufReader<std::fs::File>>> {
    let path = dir.join(file);
    let f = std::fs::File::open(&path).map_err(|e| Error::io(&path, e))?;
    Ok(Bin { r: BufReader::new(f), path })
}

/// Reads a COLMAP binary model from a directory.
pub fn read_binary_model(dir: &Path) -> Result<ColmapModel> {
    let mut model = ColmapModel::default();
    let mut b = open(dir, "cameras.bin")?;
    for _ in 0..b.count(1 << 24)? {
        let id = b.u32()?;
        let model_id = b.i32()?;
        let model_kind = CameraModel::from_colmap_id(model_id).ok_or_else(|| {
            Error::Invalid(format!("{}: camera {id} uses COLMAP model id {model_id}, which this toolkit does not support (use SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL or OPENCV)", b.path.display()))
        })?;
        let width = b.u64()? as u32;
        let height = b.u64()? as u32;
        let params = (0..model_kind.num_params()).map(|_| b.f64()).collect::<Result<Vec<_>>>()?;
        model.cameras.insert(id, Camera::new(model_kind, width, height, params)?);
    }
    let mut b = open(dir, "images.bin")?;
    for _ in 0..b.count(1 << 24)? {
        let id = b.u32()?;
        let q = [b.f64()?, b.f64()?, b.f64()?, b.f64()?];
        let t = [b.f64()?, b.f64()?, b.f64()?];
        let camera_id = b.u32()?;
        let name = b.name()?;
        let n = b.count(1 << 26)?;
        let mut points2d = Vec::with_capacity(n);
        for _ in 0..n {
            points2d.push((b.f64()?, b.f64()?, b.u64()?));
        }
        model.images.insert(id, ColmapImage { name, camera_id, pose: Pose::from_qt(q, t), points2d });
    }
    let mut b = open(dir, "points3D.bin")?;
    for _ in 0..b.count(1 << 32)? {
        let id = b.u64()?;
        let xyz = Vector3::new(b.f64()?, b.f64()?, b.f64()?);
        let rgb = [b.u8()?, b.u8()?, b.u8()?];
        let error = b.f64()?;
        let n = b.count(1 << 24)?;
        let mut track = Vec::with_capacity(n);
        for _ in 0..n {
            track.push((b.u32()?, b.u32()?));
        }
        model.points.insert(id, ColmapPoint { xyz, rgb, error, track });
    }
    model.validate(dir)?;
    Ok(model)
}

impl ColmapModel {
    /// Every reference resolves: images to cameras, tracks to images and 2D points.
    pub fn validate(&self, dir: &Path) -> Result<()> {
        let bad = |why: String| Error::Invalid(format!("COLMAP model in {}: {why}", dir.display()));
        for (id, im) in &self.images {
            if !self.cameras.contains_key(&im.camera_id) {
                return Err(bad(format!("image {id} refers to missing camera {}", im.camera_id)));
            }
        }
        for (pid, p) in &self.points {
            for &(img, idx) in &p.track {
                let im = self.images.get(&img).ok_or_else(|| bad(format!("point {pid} is observed by missing image {img}")))?;
                if idx as usize >= im.points2d.len() {
                    return Err(bad(format!("point {pid} refers to 2D point {idx} of image {img}, which has {}", im.points2d.len())));
                }
            }
        }
        Ok(())
    }

    /// Writes the model in COLMAP's text format (cameras.txt, images.txt, points3D.txt).
    pub fn write_text(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        let write = |file: &str, body: String| crate::files::write_atomically(&dir.join(file), body.as_bytes());
        let mut cams = String::from("# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n");
        for (id, c) in &self.cameras {
            let params: Vec<String> = c.params.iter().map(|p| format!("{p}")).collect();
            cams += &format!("{id} {} {} {} {}\n", c.model.name(), c.width, c.height, params.join(" "));
        }
        write("cameras.txt", cams)?;
        let mut imgs = String::from("# Image list with two lines of data per image:\n#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n#   POINTS2D[] as (X, Y, POINT3D_ID)\n");
        for (id, im) in &self.images {
            let q = im.pose.qvec();
            let t = im.pose.tvec();
            imgs += &format!("{id} {} {} {} {} {} {} {} {} {}\n", q[0], q[1], q[2], q[3], t[0], t[1], t[2], im.camera_id, im.name);
            let pts: Vec<String> = im
                .points2d
                .iter()
                .map(|&(x, y, p)| if p == INVALID_POINT3D_ID { format!("{x} {y} -1") } else { format!("{x} {y} {p}") })
                .collect();
            imgs += &pts.join(" ");
            imgs.push('\n');
        }
        write("images.txt", imgs)?;
        let mut pts = String::from("# 3D point list with one line of data per point:\n#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n");
        for (id, p) in &self.points {
            let track: Vec<String> = p.track.iter().map(|(i, k)| format!("{i} {k}")).collect();
            pts += &format!("{id} {} {} {} {} {} {} {} {}\n", p.xyz.x, p.xyz.y, p.xyz.z, p.rgb[0], p.rgb[1], p.rgb[2], p.error, track.join(" "));
        }
        write("points3D.txt", pts)
    }
}
