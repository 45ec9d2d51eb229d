//! Compiles the C++ shim (`shim/c10d_shim.cpp`) against the libtorch that torch-sys links, and
//! links it to libtorch_cpu (and libtorch_cuda with the `nccl` feature).
//!
//! torch-sys exports the directory of the libtorch libraries it linked as
//! `DEP_TCH_LIBTORCH_LIB` (its `links = "tch"`); the headers sit beside it in `../include`, in
//! the PyPI wheel (`torch/lib`, `torch/include`) and the libtorch archive alike. The compiler
//! flags are torch-sys's own: C++20, `-D_GLIBCXX_USE_CXX11_ABI` from `LIBTORCH_CXX11_ABI`
//! (default 1, the only ABI torch 2.15 ships for Linux; a wrong value fails at link time, since
//! every `std::string` in a c10d signature mangles differently) and `GLOG_USE_GLOG_EXPORT`.
//! The gloo headers that torch does not ship are stood in for by `shim/gloo_stub/` (see its
//! README). With `nccl`, ProcessGroupNCCL.hpp needs CUDA's and NCCL's headers: from `CUDA_HOME`
//! / `NCCL_HOME` when set, else from the wheels beside torch (`nvidia/*/include`).

use std::env;
use std::path::{Path, PathBuf};

fn main() {
    for file in [
        "shim/c10d_shim.cpp",
        "shim/c10d_shim.h",
        "shim/gloo_stub/gloo/algorithm.h",
        "shim/gloo_stub/gloo/common/error.h",
        "shim/gloo_stub/gloo/context.h",
        "shim/gloo_stub/gloo/rendezvous/store.h",
        "shim/gloo_stub/gloo/transport/device.h",
    ] {
        println!("cargo:rerun-if-changed={file}");
    }
    for var in ["DEP_TCH_LIBTORCH_LIB", "LIBTORCH_CXX11_ABI", "CUDA_HOME", "NCCL_HOME"] {
        println!("cargo:rerun-if-env-changed={var}");
    }
    if env::var_os("DOCS_RS").is_some() {
        return;
    }
    let Some(lib_dir) = env::var_os("DEP_TCH_LIBTORCH_LIB").map(PathBuf::from) else {
        panic!("torch-sys did not report its libtorch directory (DEP_TCH_LIBTORCH_LIB); nrseg-dist needs its headers");
    };
    let include = lib_dir.parent().map(|torch| torch.join("include")).filter(|dir| dir.is_dir()).unwrap_or_else(|| {
        panic!("no libtorch headers beside {} (expected ../include)", lib_dir.display());
    });
    let abi = env::var("LIBTORCH_CXX11_ABI").unwrap_or_else(|_| "1".to_owned());
    let cuda = env::var_os("CARGO_FEATURE_NCCL").is_some();

    let mut build = cc::Build::new();
    build
        .cpp(true)
        .pic(true)
        .std("c++20")
        .include("shim")
        .include("shim/gloo_stub")
        .define("_GLIBCXX_USE_CXX11_ABI", abi.as_str())
        .define("GLOG_USE_GLOG_EXPORT", None)
        // libtorch's headers warn in ways this file cannot fix; they are system headers here.
        .flag("-isystem")
        .flag(include.to_str().expect("UTF-8 libtorch path"))
        .flag("-isystem")
        .flag(include.join("torch/csrc/api/include").to_str().expect("UTF-8 libtorch path"))
        .flag_if_supported("-Wno-unused-parameter")
        .file("shim/c10d_shim.cpp");
    if cuda {
        build.define("NRSEG_DIST_NCCL", None);
        for dir in cuda_includes(&lib_dir) {
            build.flag("-isystem").flag(dir.to_str().expect("UTF-8 CUDA path"));
        }
    }
    build.compile("nrseg_dist_shim");

    println!("cargo:rustc-link-search=native={}", lib_dir.display());
    println!("cargo:rustc-link-lib=torch_cpu");
    println!("cargo:rustc-link-lib=c10");
    if cuda {
        println!("cargo:rustc-link-lib=torch_cuda");
        println!("cargo:rustc-link-lib=c10_cuda");
    }
    // This crate's tests and examples run without LD_LIBRARY_PATH.
    println!("cargo:rustc-link-arg=-Wl,-rpath,{}", lib_dir.display());
}

/// The directories holding CUDA's runtime headers (with `crt/host_config.h`, which the CUDA
/// toolkit has and the `nvidia-cuda-runtime` wheel lacks) and `nccl.h`.
fn cuda_includes(lib_dir: &Path) -> Vec<PathBuf> {
    let site_packages = lib_dir.parent().and_then(Path::parent);
    let wheel_includes: Vec<PathBuf> = site_packages
        .and_then(|sp| std::fs::read_dir(sp.join("nvidia")).ok())
        .into_iter()
        .flatten()
        .filter_map(Result::ok)
        .map(|entry| entry.path().join("include"))
        .collect();
    let candidates = |home: &str| -> Vec<PathBuf> {
        env::var_os(home)
            .map(|h| PathBuf::from(h).join("include"))
            .into_iter()
            .chain([PathBuf::from("/usr/local/cuda/include")])
            .chain(wheel_includes.iter().cloned())
            .collect()
    };
    let find = |home: &str, header: &str, hint: &str| -> PathBuf {
        candidates(home)
            .into_iter()
            .find(|dir| dir.join(header).is_file())
            .unwrap_or_else(|| panic!("the `nccl` feature needs {header}: {hint}"))
    };
    let mut dirs = vec![
        find("CUDA_HOME", "cuda_runtime_api.h", "set CUDA_HOME to a CUDA toolkit matching torch's (13.x)"),
        find(
            "CUDA_HOME",
            "crt/host_config.h",
            "set CUDA_HOME to a CUDA toolkit matching torch's (13.x), or pip install nvidia-cuda-nvcc of that version beside torch",
        ),
        find("NCCL_HOME", "nccl.h", "set NCCL_HOME, or keep the nvidia-nccl wheel that torch installs"),
    ];
    dirs.dedup();
    dirs
}
