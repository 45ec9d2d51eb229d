//! Makes `nrseg-train` (and the test binaries) find libtorch without `LD_LIBRARY_PATH`.
//!
//! torch-sys exports the libtorch directory it linked against as `DEP_TCH_LIBTORCH_LIB` (its
//! `links = "tch"`); we bake that directory into the binaries' rpath. With the `cuda` feature,
//! libtorch_cuda is linked with `--no-as-needed`: nothing references its symbols directly, so
//! the linker would otherwise drop it and `Cuda::is_available()` would be false on GPU machines.

fn main() {
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    let Ok(lib_dir) = std::env::var("DEP_TCH_LIBTORCH_LIB") else {
        println!(
            "cargo:warning=torch-sys did not report its libtorch directory; set LD_LIBRARY_PATH to torch/lib to run nrseg-train"
        );
        return;
    };
    println!("cargo:rustc-link-arg=-Wl,-rpath,{lib_dir}");
    if std::env::var_os("CARGO_FEATURE_CUDA").is_some() {
        println!("cargo:rustc-link-arg=-Wl,--no-as-needed");
        println!("cargo:rustc-link-arg=-L{lib_dir}");
        println!("cargo:rustc-link-arg=-ltorch_cuda");
        println!("cargo:rustc-link-arg=-Wl,--as-needed");
    }
}
