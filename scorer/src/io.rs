//! Atomic file output: every file is written to a temporary sibling and renamed into place, so
//! a reader never sees a half-written file and a killed run leaves no truncated output. Files
//! get the permissions a new file gets under the umask ([`nrseg_schemas::atomic`]).

use std::io::Write;
use std::path::Path;

/// Writes `bytes` to `path` via a temporary file in the same directory and a rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let mut tmp = nrseg_schemas::atomic::temp_sibling(dir)?;
    tmp.write_all(bytes)?;
    tmp.as_file().sync_data()?;
    tmp.persist(path).map_err(|e| e.error)?;
    Ok(())
}

/// Encodes `img` as PNG and writes it atomically.
pub fn write_png_atomic(path: &Path, img: &image::DynamicImage) -> std::io::Result<()> {
    let mut buf = std::io::Cursor::new(Vec::new());
    img.write_to(&mut buf, image::ImageFormat::Png).map_err(std::io::Error::other)?;
    write_atomic(path, buf.get_ref())
}
