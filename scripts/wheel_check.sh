#!/usr/bin/env bash
# Builds the pgcm-score wheel, installs it into a throwaway venv that holds nothing else (pip
# brings its one dependency, onnxruntime), and scores fixture-world frames with the installed
# command from outside the checkout, with no --ort-lib, no ORT_DYLIB_PATH and no venv activated:
# the installed pgcm-score must find ONNX Runtime in its own environment. `just test` runs it
# with `--profile wheel-check` (Cargo.toml says why); without a flag it checks a release wheel.
set -euo pipefail

profile=release
if [ "${1:-}" = --profile ]; then profile="${2:?--profile needs a cargo profile name}"; fi
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
work="$(mktemp -d "${TMPDIR:-/tmp}/pgcm-wheel-check.XXXXXX")"
trap 'rm -rf "$work"' EXIT

echo "wheel-check: building the wheel (cargo profile $profile)"
(cd "$root" && maturin build --quiet --profile "$profile" --locked --out "$work/wheels")
wheel="$(ls "$work"/wheels/pgcm_score-*.whl)"
echo "wheel-check: $(basename "$wheel") ($(du -h "$wheel" | cut -f1))"

python3 -m venv "$work/venv"
"$work/venv/bin/python" -m pip install -q --disable-pip-version-check "$wheel"
echo "wheel-check: installed into a fresh venv: $("$work/venv/bin/python" -m pip list --format=freeze | tr '\n' ' ')"

# A fixture world to score: the one `just test`'s suites generated under the target directory
# (nrseg_fixtures::shared_world; the newest when several generator versions are there), else
# fixtures/world, generated first if missing. Rendering a world with this profile's unoptimised
# nrseg-fixtures took minutes; the suites' copy is already on disk.
cache="${NRSEG_FIXTURE_CACHE:-${CARGO_TARGET_DIR:-$root/target}/fixture-worlds}"
world=""
for w in $(ls -dt "$cache"/seed7-6x10-*/ 2>/dev/null); do
  if [ -d "$w/v1.0-mini" ] && [ -d "$w/worlds/perldiff" ]; then world="${w%/}"; break; fi
done
if [ -z "$world" ]; then
  world="$root/fixtures/world"
  if [ ! -d "$world/v1.0-mini" ]; then
    (cd "$root" && cargo run --quiet --profile "$profile" -p nrseg-fixtures -- --out fixtures/world)
  fi
fi
echo "wheel-check: scoring the fixture world at $world"

# Outside the checkout (no .venv above the working directory), with a PATH that has only the
# throwaway venv and the system directories.
cd "$work"
env -u ORT_DYLIB_PATH -u VIRTUAL_ENV PATH="$work/venv/bin:/usr/bin:/bin" \
  pgcm-score --dataroot "$world" --version v1.0-mini --world perldiff \
  --model "$root/fixtures/models/fixture_segmenter.onnx" --limit 3 --quiet --json \
  --preprocess direct --input-size 384x256 \
  --out "$work/x.parquet" > "$work/summary.json"

# The manifest names the library it loaded: it must be the throwaway venv's.
"$root/.venv/bin/python" - "$work" <<'PY'
import json, sys, pyarrow.parquet as pq
work = sys.argv[1]
summary = json.load(open(f"{work}/summary.json"))
meta = pq.read_metadata(f"{work}/x.parquet").metadata
lib = meta[b"pgcm.ort_library"].decode()
rows = pq.read_table(f"{work}/x.parquet").num_rows
assert rows == 3 and summary["failed"] == 0, (rows, summary)
assert lib.startswith(f"{work}/venv/"), f"ONNX Runtime came from {lib}, not the wheel's environment"
print(f"wheel-check: ok: {rows} frames scored, mean R {summary['mean_r']:.3f}, ONNX Runtime from {lib}")
PY
