//! Label rasters a team's BEV pipeline already caches, one file per sample token.
//!
//! Two layouts are read (and written, so the formats round-trip):
//! - `<dir>/<sample_token>.npy`: NumPy `uint8` array of shape `[C, H, W]`, C order, values 0/1,
//!   channel `c` = [`BevClass`] `c`, rows = ego x (last row is the front), columns = ego y;
//! - `<dir>/<sample_token>.png`: one 8-bit grey PNG, `H` x `W`, where bit `c` of a pixel is
//!   channel `c` (PNG row 0 is grid row 0).
//!
//! `C` may be 1 to 6: the first `C` classes in channel order.

use std::path::{Path, PathBuf};

use super::{BevClass, BevGrid, BevLabels};

/// Errors reading or writing cached labels.
#[derive(Debug, thiserror::Error)]
pub enum PrecomputedError {
    /// Neither layout exists for the sample.
    #[error("no precomputed labels for sample {token} in {dir} (expected {token}.npy or {token}.png)")]
    Missing {
        /// The directory.
        dir: PathBuf,
        /// The sample token.
        token: String,
    },
    /// The file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The file is not a label raster of the expected grid.
    #[error("{path}: {problem}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        problem: String,
    },
}

fn invalid(path: &Path, problem: impl Into<String>) -> PrecomputedError {
    PrecomputedError::Invalid { path: path.to_path_buf(), problem: problem.into() }
}

/// Reads the labels of `token` from `dir` (NPY first, then PNG) and checks them against `grid`.
pub fn read(dir: &Path, token: &str, grid: BevGrid) -> Result<BevLabels, PrecomputedError> {
    let npy = dir.join(format!("{token}.npy"));
    let png = dir.join(format!("{token}.png"));
    if npy.is_file() {
        read_npy(&npy, grid)
    } else if png.is_file() {
        read_png(&png, grid)
    } else {
        Err(PrecomputedError::Missing { dir: dir.to_path_buf(), token: token.to_owned() })
    }
}

/// Parses a `[C, H, W]` `uint8` NPY file.
pub fn read_npy(path: &Path, grid: BevGrid) -> Result<BevLabels, PrecomputedError> {
    let bytes = std::fs::read(path).map_err(|source| PrecomputedError::Io { path: path.to_path_buf(), source })?;
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err(invalid(path, "not a NumPy .npy file"));
    }
    let (header_len, start) = match bytes[6] {
        1 => (usize::from(u16::from_le_bytes([bytes[8], bytes[9]])), 10),
        2 | 3 if bytes.len() >= 12 => (u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize, 12),
        v => return Err(invalid(path, format!("unsupported .npy version {v}"))),
    };
    let header = bytes
        .get(start..start + header_len)
        .and_then(|h| std::str::from_utf8(h).ok())
        .ok_or_else(|| invalid(path, "truncated .npy header"))?;
    if !(header.contains("'|u1'") || header.contains("'u1'") || header.contains("'|b1'")) {
        return Err(invalid(path, format!("dtype must be uint8 or bool, header is {header}")));
    }
    if header.contains("'fortran_order': True") {
        return Err(invalid(path, "fortran_order arrays are not supported; save with C order"));
    }
    let shape: Vec<usize> = header
        .split_once("'shape':")
        .and_then(|(_, rest)| rest.split_once('(').and_then(|(_, r)| r.split_once(')')))
        .map(|(dims, _)| dims.split(',').filter_map(|d| d.trim().parse().ok()).collect())
        .ok_or_else(|| invalid(path, "no shape in .npy header"))?;
    let [c, h, w] = shape[..] else {
        return Err(invalid(path, format!("shape must be [C, H, W], found {shape:?}")));
    };
    check_dims(path, c, h, w, grid)?;
    let data = &bytes[start + header_len..];
    if data.len() != c * h * w {
        return Err(invalid(
            path,
            format!("expected {} data bytes for shape {shape:?}, found {}", c * h * w, data.len()),
        ));
    }
    let mut packed = vec![0u8; h * w];
    for (ch, plane) in data.chunks_exact(h * w).enumerate() {
        let bit = BevClass::ALL[ch].bit();
        for (cell, &v) in packed.iter_mut().zip(plane) {
            if v != 0 {
                *cell |= bit;
            }
        }
    }
    Ok(BevLabels::from_packed(grid, packed).expect("size checked"))
}

/// Reads a bit-packed grey PNG.
pub fn read_png(path: &Path, grid: BevGrid) -> Result<BevLabels, PrecomputedError> {
    let img = image::open(path).map_err(|e| invalid(path, format!("cannot decode PNG: {e}")))?;
    let image::DynamicImage::ImageLuma8(img) = img else {
        return Err(invalid(path, "must be an 8-bit single-channel PNG with one bit per class"));
    };
    check_dims(path, 1, img.height() as usize, img.width() as usize, grid)?;
    Ok(BevLabels::from_packed(grid, img.into_raw()).expect("size checked"))
}

fn check_dims(path: &Path, c: usize, h: usize, w: usize, grid: BevGrid) -> Result<(), PrecomputedError> {
    if c == 0 || c > BevClass::ALL.len() {
        return Err(invalid(path, format!("{c} channels; expected 1 to 6")));
    }
    if h != grid.size || w != grid.size {
        return Err(invalid(path, format!("{h}x{w} cells but the label grid is {0}x{0}", grid.size)));
    }
    Ok(())
}

/// Writes `labels` as a `[6, H, W]` `uint8` NPY file (atomically).
pub fn write_npy(path: &Path, labels: &BevLabels) -> Result<(), PrecomputedError> {
    let n = labels.grid.size;
    let mut header = format!("{{'descr': '|u1', 'fortran_order': False, 'shape': (6, {n}, {n}), }}");
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut bytes = Vec::with_capacity(10 + header.len() + 6 * n * n);
    bytes.extend_from_slice(b"\x93NUMPY\x01\x00");
    bytes.extend_from_slice(&(header.len() as u16).to_le_bytes());
    bytes.extend_from_slice(header.as_bytes());
    for c in BevClass::ALL {
        bytes.extend(labels.channel(c));
    }
    crate::io::write_atomic(path, &bytes).map_err(|source| PrecomputedError::Io { path: path.to_path_buf(), source })
}

/// Writes `labels` as a bit-packed grey PNG (atomically).
pub fn write_png(path: &Path, labels: &BevLabels) -> Result<(), PrecomputedError> {
    let n = labels.grid.size as u32;
    let img = image::GrayImage::from_raw(n, n, labels.packed().to_vec()).expect("square grid");
    crate::io::write_png_atomic(path, &image::DynamicImage::ImageLuma8(img))
        .map_err(|source| PrecomputedError::Io { path: path.to_path_buf(), source })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn npy_and_png_round_trip_and_agree() {
        let grid = BevGrid { lo: -2.0, resolution: 1.0, size: 4 };
        let packed: Vec<u8> = (0..16u8).map(|i| (i * 7) & 0x3f).collect();
        let labels = BevLabels::from_packed(grid, packed).unwrap();
        let dir = tempfile::tempdir().unwrap();
        write_npy(&dir.path().join("a.npy"), &labels).unwrap();
        write_png(&dir.path().join("b.png"), &labels).unwrap();
        assert_eq!(read(dir.path(), "a", grid).unwrap(), labels);
        assert_eq!(read(dir.path(), "b", grid).unwrap(), labels);
    }

    #[test]
    fn npy_header_is_what_numpy_writes() {
        let grid = BevGrid { lo: 0.0, resolution: 1.0, size: 2 };
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x.npy");
        write_npy(&p, &BevLabels::empty(grid)).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        // What `np.save` writes for np.zeros((6, 2, 2), np.uint8) (numpy 2.4): a 118-byte
        // header padded with spaces so the data starts at byte 128, then 24 data bytes.
        let header = "{'descr': '|u1', 'fortran_order': False, 'shape': (6, 2, 2), }";
        let mut expected = b"\x93NUMPY\x01\x00\x76\x00".to_vec();
        expected.extend_from_slice(header.as_bytes());
        expected.resize(127, b' ');
        expected.push(b'\n');
        expected.resize(152, 0);
        assert_eq!(bytes, expected);
    }

    #[test]
    fn wrong_grid_and_missing_files_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let small = BevGrid { lo: 0.0, resolution: 1.0, size: 2 };
        write_npy(&dir.path().join("t.npy"), &BevLabels::empty(small)).unwrap();
        let err = read(dir.path(), "t", BevGrid::default()).unwrap_err().to_string();
        assert!(err.contains("t.npy") && err.contains("2x2") && err.contains("200x200"), "{err}");
        let err = read(dir.path(), "nope", small).unwrap_err().to_string();
        assert!(err.contains("nope.npy") && err.contains("nope.png"), "{err}");
    }
}
