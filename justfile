# NRSeg / PGCM task runner. `just` lists the recipes; `just test` is what CI runs.
# Each recipe installs into .venv only what it runs (scripts/setup.sh; README "What each command
# installs").

set shell := ["bash", "-euo", "pipefail", "-c"]

# The project's Python environment provides libtorch (for tch) and ONNX Runtime.
export PATH := justfile_directory() + "/.venv/bin:" + env_var("PATH")
export LIBTORCH_USE_PYTORCH := "1"

# List the recipes.
default:
    @just --list

# Everything any recipe uses (the test part: ONNX Runtime, libtorch, the test oracles, Chromium).
setup: setup-test

# ONNX Runtime (CPU) into .venv: what pgcm-score and the demo need (~0.15 GB).
setup-score:
    bash scripts/setup.sh score cpu

# Same as setup-score but with onnxruntime-gpu (CUDA provider) instead of the CPU build.
setup-gpu:
    bash scripts/setup.sh score gpu

# libtorch (PyPI torch 2.15.0 with its CUDA libraries, ~5.5 GB): building and running nrseg-train.
setup-train:
    bash scripts/setup.sh train

# ONNX Runtime, libtorch, the test oracles and Debian's Chromium (~6.7 GB): what `just test` needs.
setup-test:
    bash scripts/setup.sh test cpu

# Formatting, clippy (warnings are errors), every crate's tests and the wheel check.
test: setup-test
    cargo fmt --all --check
    cargo clippy --workspace --all-targets -- -D warnings
    cargo test --workspace --doc
    if command -v cargo-nextest >/dev/null; then cargo nextest run --workspace; else cargo test --workspace --all-targets; fi
    bash scripts/wheel_check.sh --profile wheel-check

# Criterion benchmarks of every crate (numbers under target/criterion).
bench: setup-test
    cargo bench --workspace

# Generate the fixture world (docs/fixtures.md): same seed and sizes, same bytes; replaces `out`.
fixtures seed="7" scenes="6" samples="10" out="fixtures/world":
    cargo run --release -p nrseg-fixtures -- --seed {{seed}} --scenes {{scenes}} --samples {{samples}} --out {{out}}

# Generate the fixture world if needed, score its PerLDiff and MagicDrive outputs, print a summary.
demo: setup-score
    cargo build --release -p pgcm -p nrseg-fixtures
    if [ ! -d fixtures/world/v1.0-mini ]; then target/release/nrseg-fixtures --out fixtures/world; fi
    for w in perldiff magicdrive; do \
        target/release/pgcm-score --dataroot fixtures/world --version v1.0-mini --world $w \
            --model fixtures/models/fixture_segmenter.onnx --out out/demo/$w.parquet; \
    done
    target/release/pgcm-score summary out/demo/perldiff.parquet out/demo/magicdrive.parquet

# Put pgcm-score, nrseg-train and nrseg-fixtures into PREFIX/bin (default ~/.local/bin), linked to this checkout's .venv runtimes.
install prefix=(env_var("HOME") / ".local"): setup-score setup-train
    bash scripts/install.sh "{{prefix}}"

# Build the pgcm-score wheel (maturin, release) into target/wheels: `pip install` puts pgcm-score on PATH with onnxruntime.
wheel: setup-test
    maturin build --release --locked --out target/wheels

# Same short fixture-world run R-weighted and with --realign; both val IoUs (docs/training.md).
realign-comparison iterations="240" out="out/realign": setup-score setup-train
    cargo build --release -p pgcm -p nrseg -p nrseg-fixtures
    if [ ! -d fixtures/world/v1.0-mini ]; then target/release/nrseg-fixtures --out fixtures/world; fi
    bash scripts/realign_comparison.sh fixtures/world {{out}} {{iterations}}
