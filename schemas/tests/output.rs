//! The output rules of both binaries (`nrseg_schemas::output`) against hostile paths: files that
//! are FIFOs, devices, symbolic links or directories are refused and left as they are; a folder
//! the tool did not make is never emptied; and, as properties over arbitrary names, a name
//! derived from a flag or a table is one bounded, safe path component that no other name shares.

use std::path::{Component, Path};

use nrseg_schemas::output::{self, MAX_COMPONENT_BYTES, OutputError, OwnedDir, component};
use proptest::prelude::*;

fn mkfifo(path: &Path) {
    let status = std::process::Command::new("mkfifo").arg(path).status().unwrap();
    assert!(status.success());
}

#[test]
fn a_fifo_a_device_a_symlink_or_a_directory_is_refused_and_left_as_it_is() {
    use std::os::unix::fs::{FileTypeExt, PermissionsExt};
    let dir = tempfile::tempdir().unwrap();
    let fifo = dir.path().join("out.json");
    mkfifo(&fifo);
    let target = dir.path().join("target.json");
    std::fs::write(&target, b"kept").unwrap();
    let link = dir.path().join("link.json");
    std::os::unix::fs::symlink(&target, &link).unwrap();
    for (path, what) in [
        (fifo.as_path(), "a FIFO"),
        (Path::new("/dev/full"), "a device"),
        (link.as_path(), "a symbolic link"),
        (dir.path(), "a directory"),
    ] {
        let e = output::write_atomic(path, b"x").unwrap_err();
        assert!(matches!(&e, OutputError::Refused { .. }) && e.to_string().contains(what), "{e}");
        assert!(output::check_file(path).is_err());
    }
    assert!(std::fs::symlink_metadata(&fifo).unwrap().file_type().is_fifo(), "the FIFO is still a FIFO");
    assert!(std::fs::symlink_metadata(&link).unwrap().file_type().is_symlink());
    assert_eq!(std::fs::read(&target).unwrap(), b"kept");
    // A regular file is replaced, with a new file's permissions (not a temporary file's 0600).
    let plain = dir.path().join("plain.json");
    output::write_atomic(&plain, b"new").unwrap();
    let mode = std::fs::metadata(&plain).unwrap().permissions().mode() & 0o777;
    let reference = dir.path().join("reference");
    std::fs::write(&reference, b"").unwrap();
    assert_eq!(mode, std::fs::metadata(&reference).unwrap().permissions().mode() & 0o777);
    // An output directory that is a link or a file is refused.
    assert!(output::check_dir(&link).is_err() && output::check_dir(&target).is_err());
    assert!(output::check_dir(&dir.path().join("new")).is_ok());
}

#[test]
fn an_owned_folder_is_refused_when_its_marker_lists_paths_outside_it() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("report");
    std::fs::create_dir(&out).unwrap();
    let victim = dir.path().join("victim.txt");
    std::fs::write(&victim, b"mine").unwrap();
    let marker = serde_json::json!({
        "tool": "t", "version": "0", "run_id": "x", "files": ["../victim.txt"], "dirs": []
    });
    std::fs::write(out.join(".m.json"), marker.to_string()).unwrap();
    let e = OwnedDir::prepare(&out, ".m.json", "t").unwrap_err();
    assert!(e.to_string().contains("../victim.txt"), "{e}");
    assert!(victim.exists());
}

proptest! {
    /// Whatever a flag or a table holds, the derived name is one safe component.
    #[test]
    fn a_derived_name_is_one_bounded_safe_component(name in any::<String>()) {
        let c = component(&name);
        prop_assert!(!c.is_empty() && c.len() <= MAX_COMPONENT_BYTES, "{c:?}");
        prop_assert!(!c.starts_with('.'), "{c:?}");
        prop_assert!(c.chars().all(|ch| ch.is_ascii_alphanumeric() || "-_.".contains(ch)), "{c:?}");
        let parts: Vec<Component> = Path::new(&c).components().collect();
        prop_assert!(matches!(parts.as_slice(), [Component::Normal(_)]), "{c:?}");
        prop_assert_eq!(component(&name), c, "deterministic");
    }

    /// Names built the way hostile flags are (separators, `..`, NUL, long runs) stay apart.
    #[test]
    fn two_different_names_never_share_a_component(
        a in "[a-z./\\\\\0 ]{0,12}|[a-z]{90,300}",
        b in "[a-z./\\\\\0 ]{0,12}|[a-z]{90,300}",
    ) {
        prop_assume!(a != b);
        prop_assert_ne!(component(&a), component(&b));
    }

    /// A name that is already safe and short is kept as it is (world and variant folders keep
    /// their names).
    #[test]
    fn a_safe_name_is_kept(name in "[a-zA-Z0-9_][a-zA-Z0-9_.-]{0,60}") {
        prop_assert_eq!(component(&name), name);
    }
}
