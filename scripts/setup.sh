#!/usr/bin/env bash
# Creates or refreshes the project's Python environment (.venv) with what one kind of command
# needs, and nothing more:
#
#   scripts/setup.sh score [cpu|gpu]   ONNX Runtime (PyPI onnxruntime / onnxruntime-gpu 1.31.1):
#                                      pgcm-score and `just demo`                    (~0.15 GB)
#   scripts/setup.sh train             libtorch (PyPI torch 2.15.0, with the CUDA libraries PyPI's
#                                      Linux wheel always brings): building and running nrseg-train
#                                                                                    (~5.5 GB)
#   scripts/setup.sh test [cpu|gpu]    score + train + the test oracles (onnx, pyarrow, polars,
#                                      DuckDB, pandas, the nuScenes devkit, Pillow, transformers,
#                                      maturin, ...) and Debian's Chromium: `just test`  (~6.7 GB)
#
# Each part is stamped (.venv/.nrseg-setup-<part>, a hash of its requirement files): a part whose
# stamp matches and whose imports work is left alone, so every recipe can call this first.
# Nothing here asks for a password: Chromium (test part only) is installed when running as root or
# with password-less sudo, otherwise the script says what to run and the browser test fails with
# the same advice.
set -euo pipefail

usage="usage: scripts/setup.sh score|train|test [cpu|gpu]"
part="${1:-}"
flavor="${2:-cpu}"
case "$flavor" in
  cpu) ort_pkg=onnxruntime; other_pkg=onnxruntime-gpu ;;
  gpu) ort_pkg=onnxruntime-gpu; other_pkg=onnxruntime ;;
  *) echo "setup: unknown flavour '$flavor' (expected cpu or gpu); $usage" >&2; exit 2 ;;
esac
case "$part" in
  score) parts=(score) ;;
  train) parts=(train) ;;
  test) parts=(score train test) ;;
  *) echo "setup: unknown part '${part}'; $usage" >&2; exit 2 ;;
esac

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="$root/.venv"
py="$venv/bin/python"
reqdir="$root/python"

# The requirement files of a part; the last one of `test` is installed without dependencies.
requirements() {
  case "$1" in
    score) echo "$reqdir/requirements-score-$flavor.txt" ;;
    train) echo "$reqdir/requirements-train.txt" ;;
    test) echo "$reqdir/requirements-test.txt $reqdir/requirements-nodeps.txt" ;;
  esac
}

# What a part's stamp holds: the flavour where it matters, and a hash of its requirement files.
stamp_value() {
  local tag="any"
  [ "$1" = score ] && tag="$flavor"
  # shellcheck disable=SC2046
  echo "$tag $(cat $(requirements "$1") | sha256sum | cut -c1-16)"
}

# Prints what a part provides; fails when it is not usable.
check_part() {
  case "$1" in
    score) "$py" - <<'PY'
import pathlib, onnxruntime
capi = pathlib.Path(onnxruntime.__file__).parent / "capi"
libs = sorted(capi.glob("libonnxruntime.so*"))
assert libs, f"no libonnxruntime.so in {capi}"
print(f"setup:   onnxruntime {onnxruntime.__version__} ({libs[0]})")
PY
    ;;
    train) "$py" - <<'PY'
import pathlib, torch
print(f"setup:   torch {torch.__version__} (libtorch in {pathlib.Path(torch.__file__).parent / 'lib'})")
PY
    ;;
    test) "$py" - <<'PY'
import onnx, pyarrow, polars, duckdb, pandas, PIL, nuscenes, efficientnet_pytorch, transformers
print(f"setup:   onnx {onnx.__version__}, pyarrow {pyarrow.__version__}, polars {polars.__version__}, duckdb {duckdb.__version__}, Pillow {PIL.__version__}")
PY
      [ -x "$venv/bin/maturin" ] && echo "setup:   $("$venv/bin/maturin" --version)"
    ;;
  esac
}

# Headless Chromium for the report's browser test (scorer/tests/report_browser.rs), from Debian.
# Never fatal and never interactive.
ensure_chromium() {
  if [ -x /usr/bin/chromium ]; then
    echo "setup: chromium present ($(/usr/bin/chromium --version 2>/dev/null | head -n1))"
    return
  fi
  local sudo=""
  if [ "$(id -u)" -ne 0 ]; then
    if command -v sudo >/dev/null 2>&1 && sudo -n true 2>/dev/null; then
      sudo="sudo -n"
    else
      echo "setup: WARNING: /usr/bin/chromium is missing and installing it needs root; run 'sudo apt-get install chromium' once, or the report browser test fails"
      return
    fi
  fi
  if ! command -v apt-get >/dev/null 2>&1; then
    echo "setup: WARNING: /usr/bin/chromium is missing and apt-get is unavailable; the report browser test will fail (install Debian's chromium)"
    return
  fi
  echo "setup: installing Debian package chromium (${sudo:+$sudo }apt-get update && apt-get install -y chromium)"
  if ! { $sudo apt-get update -qq && DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq chromium >/dev/null; }; then
    echo "setup: WARNING: installing chromium failed; the report browser test will fail"
  fi
}

install_part() {
  local p="$1" stamp="$venv/.nrseg-setup-$1" want
  want="$(stamp_value "$p")"
  if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] && check_part "$p" >/dev/null 2>&1; then
    echo "setup: $p is up to date ($want)"
    return
  fi
  if [ "$p" = score ] && "$py" -m pip show -q "$other_pkg" >/dev/null 2>&1; then
    echo "setup: removing $other_pkg (the $flavor setup uses $ort_pkg; both in one environment conflict)"
    "$py" -m pip uninstall -y -q "$other_pkg"
  fi
  local files
  read -r -a files <<<"$(requirements "$p")"
  echo "setup: installing ($p) $(grep -hv '^\s*\(#\|$\)' "${files[0]}" | tr '\n' ' ')"
  "$py" -m pip install -q --disable-pip-version-check -r "${files[0]}"
  if [ "${#files[@]}" -gt 1 ]; then
    echo "setup: installing without dependencies ($p) $(grep -hv '^\s*\(#\|$\)' "${files[1]}" | tr '\n' ' ')"
    "$py" -m pip install -q --disable-pip-version-check --no-deps -r "${files[1]}"
  fi
  check_part "$p"
  echo "$want" > "$stamp"
}

if [ ! -x "$py" ]; then
  echo "setup: creating $venv"
  python3 -m venv "$venv"
fi
# The single stamp of the undivided setup (before the parts existed) says nothing about a part.
rm -f "$venv/.nrseg-setup"
for p in "${parts[@]}"; do
  install_part "$p"
done
[ "$part" = test ] && ensure_chromium
echo "setup: done ($part); .venv holds $(du -sh "$venv" 2>/dev/null | cut -f1)"
