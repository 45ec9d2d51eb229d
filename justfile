# NRSeg / PGCM task runner. `just` lists the recipes; `just test` is what CI runs.

set shell := ["bash", "-euo", "pipefail", "-c"]

# The project's Python environment provides libtorch (for tch) and ONNX Runtime.
export PATH := justfile_directory() + "/.venv/bin:" + env_var("PATH")
export LIBTORCH_USE_PYTORCH := "1"

# List the recipes.
default:
    @just --list

# Create or refresh .venv with the pinned CPU ONNX Runtime, libtorch and onnx (no-op when current).
setup:
    bash scripts/setup.sh cpu

# Same as setup but with onnxruntime-gpu (CUDA provider) instead of the CPU build.
setup-gpu:
    bash scripts/setup.sh gpu

# Formatting, clippy (warnings are errors) and every crate's tests; runs setup first.
test: setup
    cargo fmt --all --check
    cargo clippy --workspace --all-targets -- -D warnings
    cargo test --workspace --doc
    if command -v cargo-nextest >/dev/null; then cargo nextest run --workspace; else cargo test --workspace --all-targets; fi

# Criterion benchmarks of every crate (numbers under target/criterion).
bench: setup
    cargo bench --workspace
