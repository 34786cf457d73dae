//! Image decoding and resizing at the edge of the pipeline.
//!
//! JPEG, PNG and TIFF are decoded through the `image` crate with the EXIF orientation
//! applied, so that keypoints live in the frame a person sees. Networks see a copy
//! resized to a longest side; [`Resized`] maps its pixels back to the original.
//!
//! Pixel convention everywhere in the toolkit: the centre of the top-left pixel is
//! (0, 0), x to the right, y down (COLMAP uses (0.5, 0.5); the bundle converts).

use std::path::{Path, PathBuf};

use ::image::{imageops::FilterType, DynamicImage, ImageDecoder, ImageFormat, ImageReader, RgbImage};
use ndarray::Array4;

use crate::{Error, Result};

/// Decodes an image file to RGB8 with its EXIF orientation applied. Files that decode
/// only in part (a JPEG cut short, say, which the decoder would fill with grey) are
/// refused: they are lost input, not an image.
pub fn load_rgb(path: &Path) -> Result<RgbImage> {
    let fail = |reason: String| Error::ImageRead { path: path.to_path_buf(), reason };
    let bytes = std::fs::read(path).map_err(|e| fail(e.to_string()))?;
    decode_rgb(&bytes).map_err(fail)
}

/// Writes `image` as a PNG file, atomically ([`crate::files::write_atomically_with`]).
pub fn save_png(image: &RgbImage, path: &Path) -> Result<()> {
    crate::files::write_atomically_with(path, |tmp| image.save_with_format(tmp, ImageFormat::Png).map_err(|e| Error::Invalid(format!("cannot write {}: {e}", tmp.display()))))
}

/// The width and height an image file's header announces, without decoding it (so that a
/// file claiming 30,000 x 30,000 pixels can be refused before anything is allocated).
pub fn image_dimensions(bytes: &[u8]) -> std::result::Result<(u32, u32), String> {
    let (reader, _) = reader_of(bytes)?;
    reader.into_dimensions().map_err(|e| e.to_string())
}

/// A reader of an image file's bytes in memory.
type BytesReader<'a> = ImageReader<std::io::Cursor<&'a [u8]>>;

/// A reader of an image file's bytes, and its format, guessed from the content.
fn reader_of(bytes: &[u8]) -> std::result::Result<(BytesReader<'_>, ImageFormat), String> {
    let reader = ImageReader::new(std::io::Cursor::new(bytes)).with_guessed_format().map_err(|e| e.to_string())?;
    let format = reader.format().ok_or("not a JPEG, PNG or TIFF image")?;
    Ok((reader, format))
}

/// [`load_rgb`] on the bytes of an image file.
pub fn decode_rgb(bytes: &[u8]) -> std::result::Result<RgbImage, String> {
    let (reader, format) = reader_of(bytes)?;
    if format == ImageFormat::Jpeg {
        check_complete_jpeg(bytes)?;
    }
    let mut decoder = reader.into_decoder().map_err(|e| e.to_string())?;
    let orientation = decoder.orientation().map_err(|e| e.to_string())?;
    let mut image = DynamicImage::from_decoder(decoder).map_err(|e| e.to_string())?;
    image.apply_orientation(orientation);
    let rgb = image.to_rgb8();
    if rgb.width() < 16 || rgb.height() < 16 {
        return Err(format!("image is only {}x{} pixels", rgb.width(), rgb.height()));
    }
    Ok(rgb)
}

/// The `image` crate decodes JPEG leniently (as browsers do): missing scan data becomes
/// grey. A strict decode of the same bytes tells a file that ends before its last scan
/// (truncated: refused) from one with harmless non-conformance (accepted, as before).
fn check_complete_jpeg(bytes: &[u8]) -> std::result::Result<(), String> {
    use zune_core::bytestream::ZCursor;
    use zune_core::options::DecoderOptions;
    use zune_jpeg::errors::DecodeErrors;
    let options = DecoderOptions::default().set_strict_mode(true);
    match zune_jpeg::JpegDecoder::new_with_options(ZCursor::new(bytes), options).decode() {
        Err(DecodeErrors::ExhaustedData) => Err("the JPEG data ends early (the file is truncated)".into()),
        Err(DecodeErrors::FormatStatic(m)) if m.contains("end of buffer") || m.contains("End of image") => {
            Err(format!("the JPEG data ends early ({m}; the file is truncated)"))
        }
        _ => Ok(()),
    }
}

/// True for file names the toolkit treats as images (by extension).
pub fn has_image_extension(path: &Path) -> bool {
    path.extension()
        .and_then(|e| e.to_str())
        .map(|e| matches!(e.to_ascii_lowercase().as_str(), "jpg" | "jpeg" | "png" | "tif" | "tiff"))
        .unwrap_or(false)
}

/// The files of one folder (not its subfolders), in name order: images by extension, and
/// the other files, which callers list as skipped.
pub struct ImageFolder {
    pub images: Vec<PathBuf>,
    pub other_files: Vec<PathBuf>,
}

pub fn list_images(dir: &Path) -> Result<ImageFolder> {
    if !dir.is_dir() {
        return Err(Error::Invalid(format!("image folder {} does not exist or is not a folder", dir.display())));
    }
    let mut folder = ImageFolder { images: Vec::new(), other_files: Vec::new() };
    for entry in std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))? {
        let path = entry.map_err(|e| Error::io(dir, e))?.path();
        if !path.is_file() {
            continue;
        }
        if has_image_extension(&path) {
            folder.images.push(path);
        } else {
            folder.other_files.push(path);
        }
    }
    folder.images.sort();
    folder.other_files.sort();
    Ok(folder)
}

/// The file name of a path, as text (how images are named in bundles and reports).
pub fn file_name(path: &Path) -> String {
    path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default()
}

/// An image resized from an original, with the map back to original pixel coordinates.
#[derive(Clone, Debug)]
pub struct Resized {
    pub image: RgbImage,
    /// Original width divided by resized width.
    pub scale_x: f32,
    /// Original height divided by resized height.
    pub scale_y: f32,
}

impl Resized {
    /// Original-image coordinates of a point given in resized-image coordinates
    /// (pixel centres at integers in both).
    pub fn to_original(&self, x: f32, y: f32) -> (f32, f32) {
        ((x + 0.5) * self.scale_x - 0.5, (y + 0.5) * self.scale_y - 0.5)
    }

    /// Resized-image coordinates of a point given in original-image coordinates.
    pub fn from_original(&self, x: f32, y: f32) -> (f32, f32) {
        ((x + 0.5) / self.scale_x - 0.5, (y + 0.5) / self.scale_y - 0.5)
    }
}

/// An image and the resized copies the networks asked for, each made once: the
/// extractors' top level, the segmentation input and the depth input are often the same
/// size, and resizing is the costliest step outside the networks.
pub struct ImageSizes<'a> {
    original: &'a RgbImage,
    copies: std::sync::Mutex<Vec<std::sync::Arc<Resized>>>,
}

impl<'a> ImageSizes<'a> {
    pub fn new(original: &'a RgbImage) -> Self {
        ImageSizes { original, copies: Default::default() }
    }

    pub fn original(&self) -> &'a RgbImage {
        self.original
    }

    /// The image resized to exactly `width` x `height` ([`resize_exact`]), made once.
    pub fn exact(&self, width: u32, height: u32) -> std::sync::Arc<Resized> {
        let mut copies = self.copies.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
        if let Some(found) = copies.iter().find(|r| r.image.dimensions() == (width, height)) {
            return found.clone();
        }
        let made = std::sync::Arc::new(resize_exact(self.original, width, height));
        copies.push(made.clone());
        made
    }

    /// The image resized to a longest side of at most `max_side` ([`resize_to_longest_side`]), made once.
    pub fn longest_side(&self, max_side: u32) -> std::sync::Arc<Resized> {
        let (w, h) = fit_longest_side(self.original.width(), self.original.height(), max_side);
        self.exact(w, h)
    }

    /// The image resized to a longest side of exactly `side`, enlarged when it is smaller, made once.
    pub fn scaled_longest_side(&self, side: u32) -> std::sync::Arc<Resized> {
        let (w, h) = (self.original.width(), self.original.height());
        let s = side as f64 / w.max(h).max(1) as f64;
        self.exact(((w as f64 * s).round() as u32).max(1), ((h as f64 * s).round() as u32).max(1))
    }
}

/// Resizes so that the longest side is at most `max_side` (never enlarges).
pub fn resize_to_longest_side(image: &RgbImage, max_side: u32) -> Resized {
    let (w, h) = image.dimensions();
    let (nw, nh) = fit_longest_side(w, h, max_side);
    resize_exact(image, nw, nh)
}

/// The size of a `width` x `height` image scaled down so its longest side is at most `max_side`.
pub fn fit_longest_side(width: u32, height: u32, max_side: u32) -> (u32, u32) {
    let longest = width.max(height);
    if longest <= max_side {
        return (width, height);
    }
    let s = max_side as f64 / longest as f64;
    (((width as f64 * s).round() as u32).max(1), ((height as f64 * s).round() as u32).max(1))
}

/// Original pixels per pixel of the image resized to a longest side of `max_side` (1 when
/// it is not resized): the factor from the resolution features were found at to the
/// original one.
pub fn resize_factor(width: u32, height: u32, max_side: u32) -> f64 {
    let (w, h) = fit_longest_side(width, height, max_side);
    width.max(height) as f64 / w.max(h).max(1) as f64
}

/// Resizes to exactly `width` x `height` (aspect ratio not kept), e.g. for fixed-size networks.
pub fn resize_exact(image: &RgbImage, width: u32, height: u32) -> Resized {
    let (w, h) = image.dimensions();
    let resized = if (w, h) == (width, height) {
        image.clone()
    } else {
        ::image::imageops::resize(image, width, height, FilterType::Triangle)
    };
    Resized { image: resized, scale_x: w as f32 / width as f32, scale_y: h as f32 / height as f32 }
}

/// The network input contract of the model manifest: float32 NCHW, batch 1, RGB in [0, 1].
/// The image is padded at the right and bottom (edge pixels repeated) so that both sides
/// are multiples of `size_multiple`; padding never moves a pixel, so coordinates stay valid.
pub fn to_network_input(image: &RgbImage, size_multiple: u32) -> Array4<f32> {
    let m = size_multiple.max(1);
    let (w, h) = (image.width() as usize, image.height() as usize);
    let (pw, ph) = (w.div_ceil(m as usize) * m as usize, h.div_ceil(m as usize) * m as usize);
    let mut input = Array4::<f32>::zeros((1, 3, ph, pw));
    if w == 0 || h == 0 {
        return input;
    }
    let raw = image.as_raw();
    // The array is standard (C) order: plane c, row y starts at (c * ph + y) * pw.
    if let Some(data) = input.as_slice_mut() {
        for c in 0..3 {
            for y in 0..ph {
                let src = &raw[y.min(h - 1) * w * 3..][..w * 3];
                let row = &mut data[(c * ph + y) * pw..][..pw];
                for (x, v) in row[..w].iter_mut().enumerate() {
                    *v = src[x * 3 + c] as f32 / 255.0;
                }
                let edge = row[w - 1];
                row[w..].iter_mut().for_each(|v| *v = edge);
            }
        }
    }
    input
}

/// Warps an image by a homography `h` (source to destination pixel coordinates) into a
/// `width` x `height` canvas with bilinear sampling; pixels from outside the source are black.
pub fn warp_homography(image: &RgbImage, h: &nalgebra::Matrix3<f64>, width: u32, height: u32) -> RgbImage {
    let inv = h.try_inverse().unwrap_or_else(nalgebra::Matrix3::identity);
    let (sw, sh) = (image.width() as f64, image.height() as f64);
    let mut out = RgbImage::new(width, height);
    for (x, y, px) in out.enumerate_pixels_mut() {
        let Some((sx, sy)) = crate::geometry::apply_homography(&inv, x as f64, y as f64) else { continue };
        if sx < 0.0 || sy < 0.0 || sx > sw - 1.0 || sy > sh - 1.0 {
            continue;
        }
        let (x0, y0) = (sx.floor() as u32, sy.floor() as u32);
        let (x1, y1) = ((x0 + 1).min(image.width() - 1), (y0 + 1).min(image.height() - 1));
        let (fx, fy) = (sx - x0 as f64, sy - y0 as f64);
        for c in 0..3 {
            let g = |xx: u32, yy: u32| image.get_pixel(xx, yy)[c] as f64;
            let v = (g(x0, y0) * (1.0 - fx) + g(x1, y0) * fx) * (1.0 - fy) + (g(x0, y1) * (1.0 - fx) + g(x1, y1) * fx) * fy;
            px[c] = v.round().clamp(0.0, 255.0) as u8;
        }
    }
    out
}

/// A photometric change: gamma, then brightness gain, then Gaussian blur, then additive
/// Gaussian noise (8-bit units), deterministic from `seed`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Photometric {
    pub gamma: f32,
    pub gain: f32,
    pub blur_sigma: f32,
    pub noise_sigma: f32,
}

pub fn apply_photometric(image: &RgbImage, change: &Photometric, seed: u64) -> RgbImage {
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};
    let mut out = image.clone();
    for p in out.pixels_mut() {
        for c in 0..3 {
            let v = (p[c] as f32 / 255.0).powf(change.gamma) * change.gain;
            p[c] = (v * 255.0).round().clamp(0.0, 255.0) as u8;
        }
    }
    if change.blur_sigma > 0.0 {
        out = ::image::imageops::blur(&out, change.blur_sigma);
    }
    let noise = Normal::new(0.0f32, change.noise_sigma).ok().filter(|_| change.noise_sigma > 0.0);
    if let Some(noise) = noise {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        for p in out.pixels_mut() {
            for c in 0..3 {
                let v = p[c] as f32 + noise.sample(&mut rng);
                p[c] = v.round().clamp(0.0, 255.0) as u8;
            }
        }
    }
    out
}

/// The colour of the pixel nearest to (x, y), clamped to the image.
pub fn pixel_colour(image: &RgbImage, x: f32, y: f32) -> [u8; 3] {
    let xi = (x.round().max(0.0) as u32).min(image.width() - 1);
    let yi = (y.round().max(0.0) as u32).min(image.height() - 1);
    image.get_pixel(xi, yi).0
}

/// Bilinear sample of a single-channel row-major map at (x, y), clamped at the border.
pub fn sample_bilinear(map: &[f32], width: usize, height: usize, x: f32, y: f32) -> f32 {
    let x = x.clamp(0.0, (width - 1) as f32);
    let y = y.clamp(0.0, (height - 1) as f32);
    let x0 = x.floor() as usize;
    let y0 = y.floor() as usize;
    let x1 = (x0 + 1).min(width - 1);
    let y1 = (y0 + 1).min(height - 1);
    let fx = x - x0 as f32;
    let fy = y - y0 as f32;
    let at = |xx: usize, yy: usize| map[yy * width + xx];
    let top = at(x0, y0) * (1.0 - fx) + at(x1, y0) * fx;
    let bottom = at(x0, y1) * (1.0 - fx) + at(x1, y1) * fx;
    top * (1.0 - fy) + bottom * fy
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resize_maps_coordinates_back_to_original() {
        let img = RgbImage::new(2000, 1000);
        let r = resize_to_longest_side(&img, 1000);
        assert_eq!(r.image.dimensions(), (1000, 500));
        let (x, y) = r.to_original(499.5, 249.5);
        assert!((x - 999.5).abs() < 1e-3 && (y - 499.5).abs() < 1e-3, "{x} {y}");
        let (bx, by) = r.from_original(x, y);
        assert!((bx - 499.5).abs() < 1e-3 && (by - 249.5).abs() < 1e-3);
    }

    #[test]
    fn small_images_are_not_enlarged() {
        let img = RgbImage::new(300, 200);
        let r = resize_to_longest_side(&img, 1024);
        assert_eq!(r.image.dimensions(), (300, 200));
        assert_eq!((r.scale_x, r.scale_y), (1.0, 1.0));
    }

    #[test]
    fn network_input_is_padded_to_multiple_without_moving_pixels() {
        let mut img = RgbImage::new(17, 9);
        img.put_pixel(16, 8, ::image::Rgb([255, 0, 51]));
        let t = to_network_input(&img, 8);
        assert_eq!(t.shape(), &[1, 3, 16, 24]);
        assert_eq!(t[[0, 0, 8, 16]], 1.0);
        assert!((t[[0, 2, 8, 16]] - 0.2).abs() < 1e-6);
        // edge replicated into the padding
        assert_eq!(t[[0, 0, 15, 23]], 1.0);
    }

    #[test]
    fn bilinear_sample_interpolates() {
        let map = [0.0, 1.0, 2.0, 3.0];
        assert!((sample_bilinear(&map, 2, 2, 0.5, 0.5) - 1.5).abs() < 1e-6);
        assert_eq!(sample_bilinear(&map, 2, 2, 5.0, -3.0), 1.0);
    }

    #[test]
    fn non_image_file_is_a_clear_error() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("notes.jpg");
        std::fs::write(&p, b"this is not a jpeg").unwrap();
        let err = load_rgb(&p).unwrap_err().to_string();
        assert!(err.contains("notes.jpg"), "{err}");
    }

    #[test]
    fn a_truncated_jpeg_is_refused_and_a_complete_one_is_not() {
        let mut img = RgbImage::new(256, 192);
        for (x, y, p) in img.enumerate_pixels_mut() {
            *p = ::image::Rgb([(x * 7 % 256) as u8, (y * 3 % 256) as u8, ((x ^ y) % 256) as u8]);
        }
        let mut jpeg = Vec::new();
        img.write_to(&mut std::io::Cursor::new(&mut jpeg), ImageFormat::Jpeg).unwrap();
        assert_eq!(decode_rgb(&jpeg).unwrap().dimensions(), (256, 192));
        let err = decode_rgb(&jpeg[..jpeg.len() / 2]).unwrap_err();
        assert!(err.contains("truncated"), "{err}");
    }
}
