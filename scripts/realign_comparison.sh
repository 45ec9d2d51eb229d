#!/usr/bin/env bash
# `just realign-comparison`: the same short training run twice on the fixture world, once with
# the synthetic frames R-weighted on their labels as annotated and once with `--realign`
# (labels moved by each frame's drift estimate, weighted by r_aligned): same seed, same
# iterations, same frames. Prints both runs' val IoU per class and mean.
#
# The fixture worlds render the val scenes, so this runs with `--protocol paper` (the paper's
# overlap of synthetic and evaluation scenes): the comparison is of which labels teach the
# layout the images show, not a leakage-free benchmark. A run of a few dozen iterations of
# the tiny encoder is noisy; read the numbers as a sanity check, not as the paper's result.
# The optimiser settings are the supervised end-to-end test's (trainer/tests/train_e2e.rs),
# with which 240 iterations learn the fixture layout; at 60 both runs still predict every cell.
#
# Usage: scripts/realign_comparison.sh WORLD_DIR OUT_DIR [ITERATIONS]
set -euo pipefail
world=${1:?usage: realign_comparison.sh WORLD_DIR OUT_DIR [ITERATIONS]}
out=${2:?usage: realign_comparison.sh WORLD_DIR OUT_DIR [ITERATIONS]}
iterations=${3:-240}
bin=${BIN:-target/release}
model=fixtures/models/fixture_segmenter.onnx
mkdir -p "$out"

manifests=()
for w in perldiff magicdrive; do
    if [ ! -f "$out/$w.parquet" ]; then
        "$bin/pgcm-score" --dataroot "$world" --version v1.0-mini --world "$w" --model "$model" \
            --drift --quiet --out "$out/$w.parquet"
    fi
    manifests+=(--manifest "$out/$w.parquet")
done

for mode in weighted realign; do
    flags=()
    [ "$mode" = realign ] && flags=(--realign)
    rm -rf "${out:?}/$mode"
    "$bin/nrseg-train" train --dataroot "$world" --version v1.0-mini --task supervised \
        "${manifests[@]}" --protocol paper "${flags[@]}" \
        --encoder tiny --image-size 64x192 --batch 4 --iterations "$iterations" --seed 11 \
        --lr 3e-2 --augment none --downsample 16 --dice-reduction pooled \
        --quiet --json --out "$out/$mode" > "$out/$mode.summary.json"
    "$bin/nrseg-train" eval --checkpoint "$out/$mode" --split val --json "$out/$mode/eval.json" > /dev/null
done

python3 - "$out" <<'EOF'
import json, sys
out = sys.argv[1]
runs = {m: json.load(open(f"{out}/{m}/eval.json"))["fused"] for m in ("weighted", "realign")}
moved = json.load(open(f"{out}/realign.summary.json")).get("synthetic_realigned")
print(f"synthetic renderings on moved labels: {moved}")
fmt = lambda v: f"{v:>12.4f}" if v is not None else f"{'absent':>12}"
print(f"{'val IoU (fused head)':<22}{'R-weighted':>12}{'--realign':>12}")
for c in runs["weighted"]["iou"]:
    print(f"{c:<22}{fmt(runs['weighted']['iou'][c])}{fmt(runs['realign']['iou'][c])}")
print(f"{'mIoU':<22}{fmt(runs['weighted']['miou'])}{fmt(runs['realign']['miou'])}")
EOF
