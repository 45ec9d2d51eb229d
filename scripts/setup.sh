#!/usr/bin/env bash
# Creates or refreshes the project's Python environment (.venv) with the pinned native runtimes:
# ONNX Runtime (CPU or GPU build, never both) and libtorch (PyPI torch). Idempotent: when the
# stamp written at the end matches the requirement files, it checks the imports and stops.
set -euo pipefail

flavor="${1:-cpu}"
case "$flavor" in
  cpu) ort_pkg=onnxruntime; other_pkg=onnxruntime-gpu ;;
  gpu) ort_pkg=onnxruntime-gpu; other_pkg=onnxruntime ;;
  *) echo "setup: unknown flavour '$flavor' (expected cpu or gpu)" >&2; exit 2 ;;
esac

root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="$root/.venv"
py="$venv/bin/python"
req="$root/python/requirements-$flavor.txt"
stamp="$venv/.nrseg-setup"
nodeps="$root/python/requirements-nodeps.txt"
want="$flavor $(cat "$root/python/requirements-common.txt" "$req" "$nodeps" | sha256sum | cut -c1-16)"

check_imports() {
  "$py" - <<'PY'
import importlib.metadata as md, pathlib, onnxruntime, torch, onnx
capi = pathlib.Path(onnxruntime.__file__).parent / "capi"
libs = sorted(capi.glob("libonnxruntime.so*"))
print(f"setup:   torch {torch.__version__} (libtorch in {pathlib.Path(torch.__file__).parent / 'lib'})")
print(f"setup:   onnxruntime {onnxruntime.__version__} ({libs[0] if libs else 'NO SHARED LIBRARY FOUND'})")
print(f"setup:   onnx {onnx.__version__}")
PY
}

# Headless Chromium for the report's browser test (scorer/tests/report_browser.rs), from Debian.
# Never fatal: without it that test fails with a message saying chromium is missing.
ensure_chromium() {
  if [ -x /usr/bin/chromium ]; then
    echo "setup: chromium present ($(/usr/bin/chromium --version 2>/dev/null | head -n1))"
  elif ! command -v apt-get >/dev/null 2>&1; then
    echo "setup: WARNING: /usr/bin/chromium is missing and apt-get is unavailable; the report browser test will fail (install Debian's chromium)"
  else
    local sudo=""
    [ "$(id -u)" -eq 0 ] || sudo="sudo"
    echo "setup: installing Debian package chromium (${sudo:+$sudo }apt-get update && apt-get install -y chromium)"
    if ! { $sudo apt-get update -qq && DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq chromium >/dev/null; }; then
      echo "setup: WARNING: installing chromium failed; the report browser test will fail"
    fi
  fi
}
ensure_chromium

if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] && check_imports >/dev/null 2>&1; then
  echo "setup: .venv is up to date ($want); nothing to do"
  exit 0
fi

if [ ! -x "$py" ]; then
  echo "setup: creating $venv"
  python3 -m venv "$venv"
fi

if "$py" -m pip show -q "$other_pkg" >/dev/null 2>&1; then
  echo "setup: removing $other_pkg (the $flavor setup uses $ort_pkg; both in one environment conflict)"
  "$py" -m pip uninstall -y -q "$other_pkg"
fi

echo "setup: installing $(grep -hv '^\s*\(#\|-r\|$\)' "$root/python/requirements-common.txt" "$req" | tr '\n' ' ')"
"$py" -m pip install -q --disable-pip-version-check -r "$req"
echo "setup: installing without dependencies $(grep -hv '^\s*\(#\|$\)' "$nodeps" | tr '\n' ' ')"
"$py" -m pip install -q --disable-pip-version-check --no-deps -r "$nodeps"

check_imports
echo "$want" > "$stamp"
echo "setup: done ($flavor)"
