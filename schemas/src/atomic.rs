//! The temporary sibling of an atomic write (write it, then rename it over the target).
//!
//! `tempfile` creates its files with mode 0600 so that nobody else can read a secret before it
//! is renamed; a manifest or a report page is no secret, and a file renamed into place should
//! carry the permissions a plain `File::create` gives it (0666 minus the umask), so that a team
//! sharing a results directory can read each other's manifests.

use std::io;
use std::path::Path;

/// A temporary file in `dir` (created if missing) with the permissions of a newly created file.
pub fn temp_sibling(dir: &Path) -> io::Result<tempfile::NamedTempFile> {
    std::fs::create_dir_all(dir)?;
    let mut b = tempfile::Builder::new();
    b.prefix(".tmp");
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        b.permissions(std::fs::Permissions::from_mode(0o666));
    }
    b.tempfile_in(dir)
}
