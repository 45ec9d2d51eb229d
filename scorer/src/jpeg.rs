//! Reading images as NRSeg's pipeline read them: JPEGs through libjpeg-turbo's decoder (the
//! `mozjpeg` crate builds it from MozJPEG's C sources), which is what Pillow decodes with, and
//! every other format through the `image` crate.
//!
//! The `image` crate's own JPEG decoder (zune-jpeg) rounds its IDCT and chroma upsampling
//! differently: up to 7 grey levels, 0.02-0.08 on average, and on the fixture's night frames
//! that moved 0.2-0.3 % of the segmenter's trainIds (`scorer/tests/jpeg_decoding.rs`,
//! docs/segmentation.md), over the 0.1 % at which the scorer must see Pillow's pixels.
//!
//! ```
//! let dir = tempfile::tempdir().unwrap();
//! let path = dir.path().join("x.jpg");
//! image::RgbImage::from_pixel(32, 16, image::Rgb([200, 30, 90])).save(&path).unwrap();
//! let img = pgcm::jpeg::open(&path).unwrap().to_rgb8();
//! assert_eq!(img.dimensions(), (32, 16));
//! assert!(img.pixels().all(|p| p.0.iter().zip([200u8, 30, 90]).all(|(a, b)| a.abs_diff(b) <= 2)));
//! assert!(pgcm::jpeg::open(&dir.path().join("missing.jpg")).is_err());
//! ```

use std::path::{Path, PathBuf};

/// Most pixels an image may have: a header claiming more is refused before anything is
/// allocated (the largest world-model output is 1600x900).
pub const MAX_PIXELS: u64 = 100_000_000;
/// Largest image file read, bytes.
pub const MAX_FILE_BYTES: u64 = 512 << 20;

/// Why an image could not be read.
#[derive(Debug, thiserror::Error)]
pub enum ImageReadError {
    /// The file could not be read.
    #[error("{} cannot be read: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// libjpeg refused the JPEG.
    #[error("{} cannot be decoded: {message}", path.display())]
    Jpeg {
        /// The file.
        path: PathBuf,
        /// libjpeg's message.
        message: String,
    },
    /// The `image` crate refused the file.
    #[error("{} cannot be decoded: {source}", path.display())]
    Image {
        /// The file.
        path: PathBuf,
        /// Why.
        source: image::ImageError,
    },
    /// Not a regular file, or one that yields more than its recorded size (a kernel
    /// pseudo-file such as `/proc/self/pagemap`).
    #[error("image {0}")]
    Input(nrseg_schemas::limits::InputError),
    /// Too many pixels or bytes.
    #[error("{} has {what}, more than the {limit} an image may have", path.display())]
    TooLarge {
        /// The file.
        path: PathBuf,
        /// What it has.
        what: String,
        /// The bound.
        limit: String,
    },
}

/// Whether `bytes` start like a JPEG (SOI marker, then a marker).
pub fn is_jpeg(bytes: &[u8]) -> bool {
    bytes.starts_with(&[0xFF, 0xD8, 0xFF])
}

/// Bytes after the end-of-image marker that a JPEG may still have (padding, a trailer).
const TRAILER_BYTES: usize = 64;

/// Decodes a JPEG in memory with libjpeg-turbo: RGB, or luma for a greyscale JPEG (a trainId
/// map), with libjpeg's defaults (ISLOW IDCT, fancy upsampling), as Pillow decodes. A file without
/// its end-of-image marker near the end is refused as truncated: libjpeg would fill the missing
/// rows with grey and only warn, where Pillow refuses it ("image file is truncated").
pub fn decode_jpeg(bytes: &[u8]) -> Result<image::DynamicImage, String> {
    let tail = &bytes[bytes.len().saturating_sub(TRAILER_BYTES + 2)..];
    if !tail.windows(2).any(|w| w == [0xFF, 0xD9]) {
        return Err("truncated JPEG: no end-of-image marker".to_owned());
    }
    let decoded = std::panic::catch_unwind(|| -> std::io::Result<image::DynamicImage> {
        let d = mozjpeg::Decompress::new_mem(bytes)?;
        let (w, h) = d.size();
        if w as u64 * h as u64 > MAX_PIXELS {
            return Err(std::io::Error::other(format!("{w}x{h} pixels, more than {MAX_PIXELS}")));
        }
        let (w32, h32) = (w as u32, h as u32);
        if d.color_space() == mozjpeg::ColorSpace::JCS_GRAYSCALE {
            let mut s = d.grayscale()?;
            let px: Vec<u8> = s.read_scanlines()?;
            s.finish()?;
            image::GrayImage::from_raw(w32, h32, px)
                .map(image::DynamicImage::ImageLuma8)
                .ok_or_else(|| std::io::Error::other("fewer scanlines than the header states"))
        } else {
            let mut s = d.rgb()?;
            let px: Vec<u8> = s.read_scanlines()?;
            s.finish()?;
            image::RgbImage::from_raw(w32, h32, px)
                .map(image::DynamicImage::ImageRgb8)
                .ok_or_else(|| std::io::Error::other("fewer scanlines than the header states"))
        }
    });
    match decoded {
        Ok(Ok(img)) => Ok(img),
        Ok(Err(e)) => Err(e.to_string()),
        Err(panic) => Err(panic
            .downcast_ref::<String>()
            .cloned()
            .or_else(|| panic.downcast_ref::<&str>().map(|s| (*s).to_owned()))
            .unwrap_or_else(|| "libjpeg failed".to_owned())),
    }
}

/// Reads an image file: a JPEG (by its first bytes, whatever its name) through libjpeg-turbo,
/// anything else through the `image` crate.
pub fn open(path: &Path) -> Result<image::DynamicImage, ImageReadError> {
    use nrseg_schemas::limits::InputError;
    // Counts the bytes read, not the size the file records (a pseudo-file records 0).
    let bytes = nrseg_schemas::limits::read_bounded(path, MAX_FILE_BYTES).map_err(|e| match e {
        InputError::Io { path, source } => ImageReadError::Io { path, source },
        InputError::TooLarge { path, len, max } => {
            ImageReadError::TooLarge { path, what: format!("{len} bytes"), limit: format!("{max} bytes") }
        }
        other => ImageReadError::Input(other),
    })?;
    if is_jpeg(&bytes) {
        return decode_jpeg(&bytes).map_err(|message| ImageReadError::Jpeg { path: path.to_owned(), message });
    }
    image::load_from_memory(&bytes).map_err(|source| ImageReadError::Image { path: path.to_owned(), source })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn broken_jpegs_are_errors_not_panics() {
        let mut buf = Vec::new();
        let img = image::RgbImage::from_fn(64, 48, |u, v| image::Rgb([u as u8 * 4, v as u8 * 5, 100]));
        jpeg_encoder::Encoder::new(&mut buf, 80).encode(img.as_raw(), 64, 48, jpeg_encoder::ColorType::Rgb).unwrap();
        assert_eq!(decode_jpeg(&buf).unwrap().to_rgb8().dimensions(), (64, 48));
        // Cut in the middle of the scan, and cut in the header: errors, no grey fill.
        for cut in [buf.len() / 2, 20, 3] {
            let r = std::panic::catch_unwind(|| decode_jpeg(&buf[..cut]));
            let e = r.unwrap_or_else(|_| panic!("decoding {cut} bytes panicked")).unwrap_err();
            assert!(e.contains("truncated"), "{e}");
        }
        // Garbage between the markers: libjpeg's fatal error, as an error.
        let mut bad = buf.clone();
        let sos = bad.windows(2).position(|w| w == [0xFF, 0xDA]).unwrap();
        bad[sos..sos + 4].copy_from_slice(&[0xFF, 0xC9, 0x00, 0x01]);
        assert!(decode_jpeg(&bad).is_err());
        // A header claiming 65500x65500 pixels: refused before any allocation.
        let mut huge = buf.clone();
        let sof = huge.windows(2).position(|w| w == [0xFF, 0xC0]).expect("a baseline SOF0");
        huge[sof + 5..sof + 9].copy_from_slice(&[0xFF, 0xDC, 0xFF, 0xDC]);
        let e = decode_jpeg(&huge).unwrap_err();
        assert!(e.contains("more than"), "{e}");
    }

    #[test]
    fn greyscale_jpegs_stay_one_channel() {
        let mut buf = Vec::new();
        let ids = image::GrayImage::from_fn(32, 32, |u, _| image::Luma([if u < 16 { 0 } else { 13 }]));
        jpeg_encoder::Encoder::new(&mut buf, 95).encode(ids.as_raw(), 32, 32, jpeg_encoder::ColorType::Luma).unwrap();
        assert!(matches!(decode_jpeg(&buf).unwrap(), image::DynamicImage::ImageLuma8(_)));
    }
}
