//! Atomic file output: every file is written to a temporary sibling and renamed into place, so
//! a reader never sees a half-written file and a killed run leaves no truncated output. Files
//! get the permissions a new file gets under the umask, and something other than a regular file
//! at the path is refused, never replaced (the workspace's rules: [`nrseg_schemas::output`]).

use std::path::Path;

/// Writes `bytes` to `path` via a temporary file in the same directory and a rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    Ok(nrseg_schemas::output::write_atomic(path, bytes)?)
}

/// Encodes `img` as PNG and writes it atomically.
pub fn write_png_atomic(path: &Path, img: &image::DynamicImage) -> std::io::Result<()> {
    let mut buf = std::io::Cursor::new(Vec::new());
    img.write_to(&mut buf, image::ImageFormat::Png).map_err(std::io::Error::other)?;
    write_atomic(path, buf.get_ref())
}
