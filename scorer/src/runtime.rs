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
pub const INSTALL_HINT: &str = "install it with `just setup` (CPU) or `just setup-gpu` (CUDA), \
which put PyPI onnxruntime==1.31.1 into the project's .venv; or `pip install onnxruntime==1.31.1` \
anywhere and pass `--ort-lib <site-packages>/onnxruntime/capi/libonnxruntime.so.1.31.1` \
(or set ORT_DYLIB_PATH to that file)";

/// Where a candidate library path came from, in the order they are tried.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum LibrarySource {
    /// The `--ort-lib` flag: used alone, a failure is final.
    Flag,
    /// The `ORT_DYLIB_PATH` environment variable.
    Env,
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

/// The candidate library paths, in the order they are tried.
///
/// An explicit `flag` is the only candidate: a user who names a file wants that file, and
/// silently loading another would hide their mistake.
pub fn candidates(flag: Option<&Path>) -> Vec<(LibrarySource, PathBuf)> {
    if let Some(p) = flag {
        return vec![(LibrarySource::Flag, p.to_path_buf())];
    }
    let mut out = Vec::new();
    if let Some(p) = std::env::var_os("ORT_DYLIB_PATH").filter(|p| !p.is_empty()) {
        out.push((LibrarySource::Env, PathBuf::from(p)));
    }
    if let Some(venv) = std::env::var_os("VIRTUAL_ENV").filter(|p| !p.is_empty()) {
        out.extend(library_in_venv(Path::new(&venv)).map(|p| (LibrarySource::ActiveVenv, p)));
    }
    if let Ok(cwd) = std::env::current_dir() {
        out.extend(venv_above(&cwd).map(|p| (LibrarySource::CwdVenv, p)));
    }
    if let Some(dir) = std::env::current_exe().ok().and_then(|e| e.parent().map(Path::to_path_buf)) {
        out.extend(venv_above(&dir).map(|p| (LibrarySource::ExeVenv, p)));
    }
    out.dedup_by(|a, b| a.1 == b.1);
    out
}

/// The ONNX Runtime library of the nearest `.venv` in `dir` or its ancestors.
fn venv_above(dir: &Path) -> Option<PathBuf> {
    dir.ancestors().map(|d| d.join(".venv")).filter(|v| v.is_dir()).find_map(|v| library_in_venv(&v))
}

/// `<venv>/lib/python3.*/site-packages/onnxruntime/capi/libonnxruntime.so.1.31.1`, if present.
fn library_in_venv(venv: &Path) -> Option<PathBuf> {
    let lib = std::fs::read_dir(venv.join("lib")).ok()?;
    let mut found: Vec<PathBuf> = lib
        .filter_map(Result::ok)
        .map(|e| e.path().join("site-packages/onnxruntime/capi").join(ORT_LIBRARY_NAME))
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
