//! Finding and loading the ONNX Runtime shared library.
//!
//! `ort` is built with `load-dynamic`, so nothing native is linked at build time and the scorer
//! builds on machines without ONNX Runtime. At start-up we look for the library in a fixed order
//! and call [`ort::init_from`] ourselves: without that explicit call a missing library would only
//! surface as a panic deep inside the first session.

use std::path::{Path, PathBuf};

/// File name of the library inside the PyPI `onnxruntime` / `onnxruntime-gpu` 1.31 wheels.
pub const ORT_LIBRARY_NAME: &str = "libonnxruntime.so.1.31.1";

/// What to tell a user who has no ONNX Runtime.
pub const INSTALL_HINT: &str = "install it with `just setup-score` (CPU) or `just setup-gpu` \
(CUDA), which put PyPI onnxruntime==1.31.1 into the project's .venv; or install the pgcm-score \
wheel, which brings it; or `pip install onnxruntime==1.31.1` anywhere and pass \
`--ort-lib <site-packages>/onnxruntime/capi/libonnxruntime.so.1.31.1` (or set ORT_DYLIB_PATH to \
that file)";

/// Where a candidate library path came from, in the order they are tried.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum LibrarySource {
    /// The `--ort-lib` flag: used alone, a failure is final.
    Flag,
    /// The `ORT_DYLIB_PATH` environment variable.
    Env,
    /// The Python environment the executable is installed in (`<prefix>/bin/pgcm-score` beside
    /// `<prefix>/lib/python3.*/site-packages/onnxruntime`): what `pip install` of the
    /// pgcm-score wheel sets up, in a venv, with `--user` or system-wide.
    ExeEnvironment,
    /// `<prefix>/lib/pgcm/libonnxruntime.so.1.31.1` beside `<prefix>/bin/pgcm-score`: the
    /// link `just install` (scripts/install.sh) leaves to the checkout's ONNX Runtime.
    ExePrefix,
    /// The active Python virtual environment (`VIRTUAL_ENV`).
    ActiveVenv,
    /// A `.venv` in the current directory or one of its parents.
    CwdVenv,
    /// A `.venv` beside the executable's build tree (the project checkout).
    ExeVenv,
}

/// Errors while loading ONNX Runtime.
#[derive(Debug, thiserror::Error)]
pub enum RuntimeError {
    /// No candidate library loaded.
    #[error("ONNX Runtime 1.31 could not be loaded ({tried}); {hint}", tried = render_tried(.tried), hint = INSTALL_HINT)]
    NotFound {
        /// Each place looked at and why it did not work.
        tried: Vec<(LibrarySource, String)>,
    },
    /// The library loaded but the environment could not be created.
    #[error("ONNX Runtime loaded from {path} but its environment failed: {source}")]
    Environment {
        /// The library file.
        path: PathBuf,
        /// The ONNX Runtime error.
        source: ort::Error,
    },
}

fn render_tried(tried: &[(LibrarySource, String)]) -> String {
    if tried.is_empty() {
        return "no candidate location".into();
    }
    tried.iter().map(|(s, why)| format!("{s:?}: {why}")).collect::<Vec<_>>().join("; ")
}

/// A loaded ONNX Runtime: the environment sessions are built under, and where it came from.
pub struct Runtime {
    /// The process-wide ONNX Runtime environment.
    pub env: ort::environment::Environment,
    /// The library file that was loaded.
    pub library: PathBuf,
    /// Which rule found it.
    pub source: LibrarySource,
}

/// What the library search looks at besides the flag: the process's own environment
/// ([`Surroundings::of_process`]), or a test's.
#[derive(Debug, Clone, Default)]
pub struct Surroundings {
    /// `ORT_DYLIB_PATH`.
    pub ort_dylib_path: Option<PathBuf>,
    /// `VIRTUAL_ENV`.
    pub virtual_env: Option<PathBuf>,
    /// The working directory.
    pub cwd: Option<PathBuf>,
    /// The running executable (symbolic links resolved, as `/proc/self/exe` gives it).
    pub exe: Option<PathBuf>,
}

impl Surroundings {
    /// This process's variables, working directory and executable.
    pub fn of_process() -> Self {
        let var = |name| std::env::var_os(name).filter(|p| !p.is_empty()).map(PathBuf::from);
        Surroundings {
            ort_dylib_path: var("ORT_DYLIB_PATH"),
            virtual_env: var("VIRTUAL_ENV"),
            cwd: std::env::current_dir().ok(),
            exe: std::env::current_exe().ok(),
        }
    }
}

/// The candidate library paths, in the order they are tried.
///
/// An explicit `flag` is the only candidate: a user who names a file wants that file, and
/// silently loading another would hide their mistake.
pub fn candidates(flag: Option<&Path>) -> Vec<(LibrarySource, PathBuf)> {
    candidates_in(flag, &Surroundings::of_process())
}

/// [`candidates`] for given surroundings.
///
/// An installed executable uses the runtime installed with it before any other environment's:
/// `pip install` of the wheel put ONNX Runtime beside it, `just install` a link to it.
///
/// ```
/// use pgcm::runtime::{candidates_in, LibrarySource, Surroundings};
/// let s = Surroundings { ort_dylib_path: Some("/opt/ort.so".into()), ..Default::default() };
/// assert_eq!(candidates_in(None, &s), vec![(LibrarySource::Env, "/opt/ort.so".into())]);
/// ```
pub fn candidates_in(flag: Option<&Path>, s: &Surroundings) -> Vec<(LibrarySource, PathBuf)> {
    if let Some(p) = flag {
        return vec![(LibrarySource::Flag, p.to_path_buf())];
    }
    let mut out = Vec::new();
    if let Some(p) = &s.ort_dylib_path {
        out.push((LibrarySource::Env, p.clone()));
    }
    let exe_dir = s.exe.as_deref().and_then(Path::parent);
    if let Some(prefix) = exe_dir.and_then(Path::parent) {
        out.extend(library_in_venv(prefix).map(|p| (LibrarySource::ExeEnvironment, p)));
        let linked = prefix.join("lib/pgcm").join(ORT_LIBRARY_NAME);
        if linked.is_file() {
            out.push((LibrarySource::ExePrefix, linked));
        }
    }
    if let Some(venv) = &s.virtual_env {
        out.extend(library_in_venv(venv).map(|p| (LibrarySource::ActiveVenv, p)));
    }
    if let Some(cwd) = &s.cwd {
        out.extend(venv_above(cwd).map(|p| (LibrarySource::CwdVenv, p)));
    }
    if let Some(dir) = exe_dir {
        out.extend(venv_above(dir).map(|p| (LibrarySource::ExeVenv, p)));
    }
    let mut seen = std::collections::HashSet::new();
    out.retain(|(_, p)| seen.insert(p.clone()));
    out
}

/// The ONNX Runtime library of the nearest `.venv` in `dir` or its ancestors.
fn venv_above(dir: &Path) -> Option<PathBuf> {
    dir.ancestors().map(|d| d.join(".venv")).filter(|v| v.is_dir()).find_map(|v| library_in_venv(&v))
}

/// `<prefix>/lib/python3.*/{site,dist}-packages/onnxruntime/capi/libonnxruntime.so.1.31.1` (a
/// venv, a `--user` prefix, or a system prefix whose Python is Debian's), if present.
fn library_in_venv(venv: &Path) -> Option<PathBuf> {
    let lib = std::fs::read_dir(venv.join("lib")).ok()?;
    let mut found: Vec<PathBuf> = lib
        .filter_map(Result::ok)
        .filter(|e| e.file_name().to_string_lossy().starts_with("python3"))
        .flat_map(|e| ["site-packages", "dist-packages"].map(|d| e.path().join(d)))
        .map(|d| d.join("onnxruntime/capi").join(ORT_LIBRARY_NAME))
        .filter(|p| p.is_file())
        .collect();
    found.sort();
    found.pop()
}

/// Loads ONNX Runtime from the first candidate that works and builds its environment.
///
/// ```no_run
/// let rt = pgcm::runtime::load(None).expect("ONNX Runtime");
/// println!("ONNX Runtime from {}", rt.library.display());
/// ```
pub fn load(flag: Option<&Path>) -> Result<Runtime, RuntimeError> {
    let mut tried = Vec::new();
    for (source, path) in candidates(flag) {
        if !path.is_file() {
            tried.push((source, format!("{} does not exist", path.display())));
            continue;
        }
        match ort::init_from(&path) {
            Ok(builder) => {
                let env = builder
                    .with_name("pgcm")
                    .build()
                    .map_err(|source| RuntimeError::Environment { path: path.clone(), source })?;
                tracing::debug!(library = %path.display(), ?source, "loaded ONNX Runtime");
                return Ok(Runtime { env, library: path, source });
            }
            Err(e) => tried.push((source, e.to_string())),
        }
    }
    Err(RuntimeError::NotFound { tried })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An empty file where a wheel or venv would put the library.
    fn plant(prefix: &Path, python: &str, packages: &str) -> PathBuf {
        let capi = prefix.join("lib").join(python).join(packages).join("onnxruntime/capi");
        std::fs::create_dir_all(&capi).unwrap();
        let lib = capi.join(ORT_LIBRARY_NAME);
        std::fs::write(&lib, b"").unwrap();
        lib
    }

    #[test]
    fn an_installed_executable_prefers_its_own_environment_to_the_active_one() {
        let tmp = tempfile::tempdir().unwrap();
        let wheel_env = tmp.path().join("wheel-env");
        let own = plant(&wheel_env, "python3.12", "site-packages");
        let active = tmp.path().join("active");
        let other = plant(&active, "python3.11", "site-packages");
        let s = Surroundings {
            virtual_env: Some(active),
            cwd: Some(tmp.path().to_path_buf()),
            exe: Some(wheel_env.join("bin/pgcm-score")),
            ..Default::default()
        };
        assert_eq!(
            candidates_in(None, &s),
            vec![(LibrarySource::ExeEnvironment, own), (LibrarySource::ActiveVenv, other)]
        );
    }

    #[test]
    fn a_system_prefix_with_debian_dist_packages_is_found() {
        let tmp = tempfile::tempdir().unwrap();
        let lib = plant(tmp.path(), "python3.11", "dist-packages");
        let s = Surroundings { exe: Some(tmp.path().join("bin/pgcm-score")), ..Default::default() };
        assert_eq!(candidates_in(None, &s), vec![(LibrarySource::ExeEnvironment, lib)]);
    }

    #[test]
    fn the_install_link_is_found_beside_the_executable_and_a_flag_overrides_everything() {
        let tmp = tempfile::tempdir().unwrap();
        let link = tmp.path().join("lib/pgcm").join(ORT_LIBRARY_NAME);
        std::fs::create_dir_all(link.parent().unwrap()).unwrap();
        std::fs::write(&link, b"").unwrap();
        let s = Surroundings { exe: Some(tmp.path().join("bin/pgcm-score")), ..Default::default() };
        assert_eq!(candidates_in(None, &s), vec![(LibrarySource::ExePrefix, link)]);
        let flag = Path::new("/somewhere/libonnxruntime.so");
        assert_eq!(candidates_in(Some(flag), &s), vec![(LibrarySource::Flag, flag.to_path_buf())]);
    }

    #[test]
    fn a_build_tree_executable_finds_the_checkout_venv_once() {
        let tmp = tempfile::tempdir().unwrap();
        let lib = plant(&tmp.path().join(".venv"), "python3.11", "site-packages");
        let s = Surroundings {
            cwd: Some(tmp.path().join("docs")),
            exe: Some(tmp.path().join("target/debug/pgcm-score")),
            ..Default::default()
        };
        assert_eq!(candidates_in(None, &s), vec![(LibrarySource::CwdVenv, lib)]);
    }
}
