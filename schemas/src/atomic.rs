//! The temporary sibling of an atomic write (write it, then rename it over the target).
//!
//! `tempfile` creates its files with mode 0600 so that nobody else can read a secret before it
//! is renamed; a manifest or a report page is no secret, and a file renamed into place should
//! carry the permissions a plain `File::create` gives it (0666 minus the umask), so that a team
//! sharing a results directory can read each other's manifests.
//!
//! The temporaries are named `.nrseg-tmp-<pid>-XXXXXX` (not `tempfile`'s `.tmpXXXXXX`, which
//! other tools use too): a directory this tool owns (a training run under its lock) can tell
//! its own temporaries a killed process left behind from a live writer's ([`writer_pid`]).

use std::io;
use std::path::Path;

/// The start of every temporary sibling's name.
pub const TEMP_PREFIX: &str = ".nrseg-tmp-";

/// A temporary file in `dir` (created if missing) with the permissions of a newly created file.
pub fn temp_sibling(dir: &Path) -> io::Result<tempfile::NamedTempFile> {
    std::fs::create_dir_all(dir)?;
    let mut b = tempfile::Builder::new();
    let prefix = format!("{TEMP_PREFIX}{}-", std::process::id());
    b.prefix(&prefix);
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        b.permissions(std::fs::Permissions::from_mode(0o666));
    }
    b.tempfile_in(dir)
}

/// The pid of the process that made the temporary sibling called `name`; `None` for any other
/// name.
///
/// ```
/// use nrseg_schemas::atomic::writer_pid;
/// assert_eq!(writer_pid(".nrseg-tmp-4242-Ab12Cd"), Some(4242));
/// assert_eq!(writer_pid(".tmpAb12Cd"), None);
/// assert_eq!(writer_pid(".nrseg-tmp-x-Ab12Cd"), None);
/// ```
pub fn writer_pid(name: &str) -> Option<i32> {
    let (pid, _) = name.strip_prefix(TEMP_PREFIX)?.split_once('-')?;
    pid.parse::<i32>().ok().filter(|&p| p > 0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_temporary_sibling_names_its_writer() {
        let dir = tempfile::tempdir().unwrap();
        let tmp = temp_sibling(&dir.path().join("new")).unwrap();
        let name = tmp.path().file_name().unwrap().to_str().unwrap().to_owned();
        assert_eq!(writer_pid(&name), Some(std::process::id() as i32), "{name}");
    }
}
