#!/usr/bin/env bash
# Installs pgcm-score, nrseg-train and nrseg-fixtures (release builds of this checkout) into
# PREFIX/bin, where a shell whose PATH has PREFIX/bin finds them (`just install`; PREFIX defaults
# to ~/.local). How the installed commands find their native runtimes:
#   - nrseg-train links libtorch with an rpath into this checkout's .venv (trainer/build.rs);
#   - pgcm-score loads ONNX Runtime through PREFIX/lib/pgcm/libonnxruntime.so.1.31.1, a link this
#     script makes to this checkout's .venv (scorer/src/runtime.rs, `LibrarySource::ExePrefix`).
# So the checkout's .venv must stay where it is; `pip install` of the pgcm-score wheel is the
# install that does not depend on the checkout. Existing files are replaced only when they are
# regular files (an earlier install); anything else at a destination is refused.
set -euo pipefail

prefix="${1:?usage: scripts/install.sh PREFIX}"
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bins=(pgcm-score nrseg-train nrseg-fixtures)

ort="$(ls "$root"/.venv/lib/python3*/site-packages/onnxruntime/capi/libonnxruntime.so.1.31.1 2>/dev/null | tail -n1 || true)"
if [ -z "$ort" ]; then
  echo "install: no ONNX Runtime in $root/.venv; run 'just setup-score' first" >&2
  exit 2
fi

bin="$prefix/bin"
lib="$prefix/lib/pgcm"
for dest in "${bins[@]/#/$bin/}"; do
  if [ -L "$dest" ] || { [ -e "$dest" ] && [ ! -f "$dest" ]; }; then
    echo "install: $dest exists and is not a regular file; not replacing it" >&2
    exit 2
  fi
done
link="$lib/libonnxruntime.so.1.31.1"
if [ -e "$link" ] && [ ! -L "$link" ]; then
  echo "install: $link exists and is not a link this script made; not replacing it" >&2
  exit 2
fi

(cd "$root" && cargo build --release --locked -p pgcm -p nrseg -p nrseg-fixtures)
mkdir -p "$bin" "$lib"
for b in "${bins[@]}"; do
  tmp="$(mktemp "$bin/.$b.XXXXXX")"
  cp "$root/target/release/$b" "$tmp"
  chmod 755 "$tmp"
  mv -f "$tmp" "$bin/$b"
done
ln -sfn "$ort" "$link"

# Prove they start from elsewhere, with no venv around, and that pgcm-score loads its runtime.
(cd / && env -u VIRTUAL_ENV -u ORT_DYLIB_PATH "$bin/pgcm-score" model "$root/fixtures/models/fixture_segmenter.onnx" >/dev/null)
(cd / && "$bin/nrseg-train" --version >/dev/null)
echo "install: ${bins[*]} -> $bin (ONNX Runtime: $link -> $ort; libtorch: rpath into $root/.venv)"
case ":$PATH:" in
  *":$bin:"*) ;;
  *) echo "install: $bin is not on your PATH; add it, e.g. echo 'export PATH=\"$bin:\$PATH\"' >> ~/.bashrc" ;;
esac
