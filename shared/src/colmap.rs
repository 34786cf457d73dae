//! COLMAP models: the binary format (`cameras.bin`, `images.bin`, `points3D.bin`) and the
//! text format (`cameras.txt`, `images.txt`, `points3D.txt`) read in Rust ([`read_model`]
//! takes either), and the text format written, so that a map can come from or go to COLMAP.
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

/// Reads a COLMAP model from a directory, binary when it has `cameras.bin`, else text.
pub fn read_model(dir: &Path) -> Result<ColmapModel> {
    if dir.join("cameras.bin").is_file() {
        read_binary_model(dir)
    } else if dir.join("cameras.txt").is_file() {
        read_text_model(dir)
    } else {
        Err(Error::Invalid(format!("{} holds no COLMAP model (neither cameras.bin nor cameras.txt); give the folder with cameras, images and points3D", dir.display())))
    }
}

/// The data lines of a COLMAP text file with their 1-based numbers: `#` comment lines
/// are skipped, empty lines kept (an image without 2D points has an empty second line).
fn text_lines(path: &Path) -> Result<Vec<(usize, String)>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    Ok(text.lines().enumerate().filter(|(_, l)| !l.trim_start().starts_with('#')).map(|(i, l)| (i + 1, l.trim().to_string())).collect())
}

/// Reads a COLMAP text model from a directory.
pub fn read_text_model(dir: &Path) -> Result<ColmapModel> {
    fn numbers<T: std::str::FromStr>(fields: &[&str], bad: &dyn Fn(&str) -> Error) -> Result<Vec<T>> {
        fields.iter().map(|f| f.parse::<T>().map_err(|_| bad(&format!("'{f}' is not a number")))).collect()
    }
    let mut model = ColmapModel::default();
    let path = dir.join("cameras.txt");
    for (n, line) in text_lines(&path)?.into_iter().filter(|(_, l)| !l.is_empty()) {
        let bad = |why: &str| Error::Invalid(format!("{}:{n}: {why} (expected `CAMERA_ID MODEL WIDTH HEIGHT PARAMS...`)", path.display()));
        let f: Vec<&str> = line.split_whitespace().collect();
        if f.len() < 4 {
            return Err(bad(&format!("{} fields", f.len())));
        }
        let kind = CameraModel::from_name(f[1]).ok_or_else(|| bad(&format!("camera model {} is not supported (use SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL or OPENCV)", f[1])))?;
        let ids: Vec<u32> = numbers(&f[..1], &bad)?;
        let size: Vec<u32> = numbers(&f[2..4], &bad)?;
        let params: Vec<f64> = numbers(&f[4..], &bad)?;
        let camera = Camera::new(kind, size[0], size[1], params).map_err(|e| bad(&e.to_string()))?;
        model.cameras.insert(ids[0], camera);
    }
    let path = dir.join("images.txt");
    let lines = text_lines(&path)?;
    // Each image is a header line and a points line; trailing empty lines are not images.
    let mut k = 0;
    while k < lines.len() {
        let (n, header) = &lines[k];
        if header.is_empty() {
            k += 1;
            continue;
        }
        let bad = |why: &str| Error::Invalid(format!("{}:{n}: {why} (expected `IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME`, then a line of `X Y POINT3D_ID`)", path.display()));
        let f: Vec<&str> = header.splitn(10, char::is_whitespace).collect();
        if f.len() < 10 {
            return Err(bad(&format!("{} fields", f.len())));
        }
        let id: u32 = f[0].parse().map_err(|_| bad("the image id is not a number"))?;
        let v: Vec<f64> = numbers(&f[1..8], &bad)?;
        let camera_id: u32 = f[8].parse().map_err(|_| bad("the camera id is not a number"))?;
        let points_line = lines.get(k + 1).map(|(_, l)| l.as_str()).unwrap_or("");
        let p: Vec<&str> = points_line.split_whitespace().collect();
        if !p.len().is_multiple_of(3) {
            return Err(bad(&format!("its points line has {} values, not a multiple of 3", p.len())));
        }
        let mut points2d = Vec::with_capacity(p.len() / 3);
        for xyz in p.chunks(3) {
            let xy: Vec<f64> = numbers(&xyz[..2], &bad)?;
            let point = if xyz[2] == "-1" { INVALID_POINT3D_ID } else { xyz[2].parse().map_err(|_| bad(&format!("'{}' is not a point id", xyz[2])))? };
            points2d.push((xy[0], xy[1], point));
        }
        let pose = Pose::from_qt([v[0], v[1], v[2], v[3]], [v[4], v[5], v[6]]);
        model.images.insert(id, ColmapImage { name: f[9].trim().to_string(), camera_id, pose, points2d });
        k += 2;
    }
    let path = dir.join("points3D.txt");
    for (n, line) in text_lines(&path)?.into_iter().filter(|(_, l)| !l.is_empty()) {
        let bad = |why: &str| Error::Invalid(format!("{}:{n}: {why} (expected `POINT3D_ID X Y Z R G B ERROR TRACK...`)", path.display()));
        let f: Vec<&str> = line.split_whitespace().collect();
        if f.len() < 8 || !(f.len() - 8).is_multiple_of(2) {
            return Err(bad(&format!("{} fields", f.len())));
        }
        let id: u64 = f[0].parse().map_err(|_| bad("the point id is not a number"))?;
        let xyz: Vec<f64> = numbers(&f[1..4], &bad)?;
        let rgb: Vec<u8> = numbers(&f[4..7], &bad)?;
        let error: f64 = f[7].parse().map_err(|_| bad("the error is not a number"))?;
        let track_ids: Vec<u32> = numbers(&f[8..], &bad)?;
        let track = track_ids.chunks(2).map(|c| (c[0], c[1])).collect();
        model.points.insert(id, ColmapPoint { xyz: Vector3::new(xyz[0], xyz[1], xyz[2]), rgb: [rgb[0], rgb[1], rgb[2]], error, track });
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

#[cfg(test)]
mod tests {
    use super::*;

    fn model() -> ColmapModel {
        let mut m = ColmapModel::default();
        m.cameras.insert(1, Camera::new(CameraModel::Pinhole, 640, 480, vec![500.25, 501.5, 320.5, 240.125]).unwrap());
        m.cameras.insert(3, Camera::simple_radial(800, 600, 700.0));
        let pose = Pose::from_qt([0.9, 0.1, -0.3, 0.2], [1.5, -2.25, 3.0]);
        m.images.insert(1, ColmapImage { name: "a b.jpg".into(), camera_id: 1, pose, points2d: vec![(10.5, 20.25, 0), (1.0, 2.0, INVALID_POINT3D_ID)] });
        m.images.insert(7, ColmapImage { name: "c.jpg".into(), camera_id: 3, pose: Pose::identity(), points2d: Vec::new() });
        m.points.insert(0, ColmapPoint { xyz: Vector3::new(0.1, 0.2, 5.0), rgb: [1, 2, 3], error: 0.5, track: vec![(1, 0)] });
        m
    }

    #[test]
    fn a_text_model_reads_back_as_written_and_read_model_finds_it() {
        let dir = tempfile::tempdir().unwrap();
        let m = model();
        m.write_text(dir.path()).unwrap();
        let back = read_model(dir.path()).unwrap();
        assert_eq!(back.cameras, m.cameras);
        assert_eq!(back.points, m.points);
        for (id, im) in &m.images {
            let b = &back.images[id];
            assert_eq!((&b.name, b.camera_id, &b.points2d), (&im.name, im.camera_id, &im.points2d));
            assert!(b.pose.position_error(&im.pose) < 1e-12 && b.pose.rotation_error_deg(&im.pose) < 1e-9);
        }
    }

    #[test]
    fn damaged_text_models_name_the_file_and_line() {
        let dir = tempfile::tempdir().unwrap();
        assert!(read_model(dir.path()).unwrap_err().to_string().contains("holds no COLMAP model"));
        model().write_text(dir.path()).unwrap();
        let images = dir.path().join("images.txt");
        let text = std::fs::read_to_string(&images).unwrap().replace("10.5 20.25 0", "10.5 20.25");
        std::fs::write(&images, text).unwrap();
        let e = read_model(dir.path()).unwrap_err().to_string();
        assert!(e.contains("images.txt:") && e.contains("multiple of 3"), "{e}");
        model().write_text(dir.path()).unwrap();
        let points = dir.path().join("points3D.txt");
        std::fs::write(&points, "0 1 2 3 4 5 6 0.5 9 0\n").unwrap();
        let e = read_model(dir.path()).unwrap_err().to_string();
        assert!(e.contains("missing image 9"), "{e}");
    }
}
