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

# Generate the fixture world (docs/fixtures.md): same seed and sizes, same bytes; replaces `out`.
fixtures seed="7" scenes="6" samples="10" out="fixtures/world":
    cargo run --release -p nrseg-fixtures -- --seed {{seed}} --scenes {{scenes}} --samples {{samples}} --out {{out}}

# Generate the fixture world if needed, score its PerLDiff and MagicDrive outputs with the
# fixture segmenter, and print a per-world summary (manifests in out/demo/).
demo: setup
    cargo build --release -p pgcm -p nrseg-fixtures
    if [ ! -d fixtures/world/v1.0-mini ]; then target/release/nrseg-fixtures --out fixtures/world; fi
    for w in perldiff magicdrive; do \
        target/release/pgcm-score --dataroot fixtures/world --version v1.0-mini --world $w \
            --model fixtures/models/fixture_segmenter.onnx --out out/demo/$w.parquet; \
    done
    target/release/pgcm-score summary out/demo/perldiff.parquet out/demo/magicdrive.parquet

# Same short fixture-world run R-weighted and with --realign; both val IoUs (docs/training.md).
realign-comparison iterations="240" out="out/realign": setup
    cargo build --release -p pgcm -p nrseg -p nrseg-fixtures
    if [ ! -d fixtures/world/v1.0-mini ]; then target/release/nrseg-fixtures --out fixtures/world; fi
    bash scripts/realign_comparison.sh fixtures/world {{out}} {{iterations}}
