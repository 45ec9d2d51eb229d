//! dist/Cargo.toml cannot inherit the workspace's lints (it denies unsafe code where the
//! workspace forbids it, so that `src/ffi.rs` alone can allow it), so its clippy table is a
//! copy: this keeps the copy equal to [workspace.lints.clippy].

use std::path::Path;

/// The `key = value` lines of `[section]` in a TOML file, comments and blank lines left out.
fn section(path: &Path, name: &str) -> Vec<String> {
    let text = std::fs::read_to_string(path).unwrap();
    let header = format!("[{name}]");
    let mut lines = text.lines().skip_while(|l| l.trim() != header);
    assert!(lines.next().is_some(), "{} has no {header}", path.display());
    lines
        .take_while(|l| !l.trim_start().starts_with('['))
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
        .map(str::to_owned)
        .collect()
}

#[test]
fn the_crates_clippy_lints_are_the_workspaces() {
    let dist = Path::new(env!("CARGO_MANIFEST_DIR"));
    let workspace = section(&dist.join("../Cargo.toml"), "workspace.lints.clippy");
    assert!(workspace.len() > 5, "{workspace:?}");
    assert_eq!(section(&dist.join("Cargo.toml"), "lints.clippy"), workspace);
}

#[test]
fn unsafe_code_is_denied_here_and_forbidden_in_the_workspace() {
    let dist = Path::new(env!("CARGO_MANIFEST_DIR"));
    assert!(
        section(&dist.join("../Cargo.toml"), "workspace.lints.rust").contains(&"unsafe_code = \"forbid\"".to_owned())
    );
    assert!(section(&dist.join("Cargo.toml"), "lints.rust").contains(&"unsafe_code = \"deny\"".to_owned()));
    // Only the FFI module lifts it.
    let allowing: Vec<String> = std::fs::read_dir(dist.join("src"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| std::fs::read_to_string(p).unwrap().contains("allow(unsafe_code)"))
        .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    assert_eq!(allowing, ["ffi.rs"]);
}
