#!/usr/bin/env bash
# The benchmark suite: PnP beside COLMAP's, MMA of the extractors, keypoint repeatability
# on the synthetic street (integer and sub-pixel keypoints), end-to-end query speed
# per stage (sacre_coeur and the synthetic scene, longest side 640 and 1024, top-K 5, 10,
# 20), float against INT8 per network and the profiles end to end (accurate, int8, fast
# and fast at 1024 px: builds, queries and serve's p50 on Herz-Jesus-P25:
# scripts/profiles.sh), the ablation of the query pipeline with recall curves, and map scaling (50, 200
# and 1,000 synthetic images), and the field page in a browser (screenshots). Everything it measures goes under OUT_DIR, and
# `bench-report` turns it into OUT_DIR/report.md with PNG plots.
#
#   scripts/benchmark.sh [OUT_DIR]          (default: ./benchmark; about 45 minutes here)
#
# Figures are medians over at least 5 queries or runs. The machine is shared: compare
# only figures from the same run.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
out="${1:-$root/benchmark}"
models="${SEMLOC_MODELS:-$root/../shared/models}"
sacre="$root/../shared/data/sacre_coeur"
bin="$root/target/release"
mkdir -p "$out"
out="$(cd "$out" && pwd)"
[ -x "$root/.venv/bin/python" ] || { echo "benchmark: run scripts/setup.sh first (no .venv)" >&2; exit 1; }
(cd "$root" && cargo build --release --workspace --bins --quiet)
: > "$out/suite_seconds.txt"
section_start=$SECONDS
section() {  # section NAME: time the previous section, announce the next
  echo "benchmark: $1" >&2
  section_start=$SECONDS
}
done_section() {
  echo "$1 $((SECONDS - section_start))" >> "$out/suite_seconds.txt"
}
peak() {  # peak FILE CMD...: run CMD, its peak resident memory (kB) and wall seconds into FILE
  /usr/bin/time -f "%M %e" -o "$1" "${@:2}"
}

section "PnP beside pycolmap (shared/benches/pnp.rs)"
(cd "$root" && PNP_OUT="$out/pnp" cargo bench -q -p shared --bench pnp) > "$out/pnp.txt"
done_section pnp

section "MMA of the extractors (tests/benches/mma.rs)"
(cd "$root" && MMA_OUT="$out/mma" cargo bench -q -p integration-tests --bench mma) > "$out/mma.txt"
done_section mma

section "keypoint repeatability on the synthetic street (tests/benches/repeatability.rs)"
(cd "$root" && REPEATABILITY_OUT="$out/repeatability" cargo bench -q -p integration-tests --bench repeatability) > "$out/repeatability.txt"
done_section repeatability

section "PyTorch comparison"
if "$root/.venv/bin/python" -c "import torch" 2> /dev/null || python3 -c "import torch" 2> /dev/null; then
  echo "PyTorch is installed, but the upstream checkpoints are not wired to a PyTorch runner in this suite." > "$out/pytorch.txt"
else
  echo "skipped: no PyTorch install on this machine (neither .venv nor the system python3 imports torch)" > "$out/pytorch.txt"
fi
cat "$out/pytorch.txt" >&2
done_section pytorch

# Query speed: one map per dataset and size, then the same queries at each top-K.
speed() {  # speed NAME IMAGES_DIR QUERY_DIR SIZE [mapper args...]
  local name=$1 images=$2 queries=$3 size=$4
  shift 4
  local dir="$out/speed/${name}_${size}"
  mkdir -p "$dir"
  "$bin/mapper" build --images "$images" --out "$dir/map.db" --models "$models" --features r2d2,disk \
    --max-image-size "$size" --cache "$out/network_outputs.sqlite" --report "$dir/build.json" --quiet "$@"
  # No --cache here: these timings are the networks' own. The pictures come from the K=10
  # run at 1024 (writing them is not part of the reported total).
  for k in 5 10 20; do
    local viz=()
    [ "$size" = 1024 ] && [ "$k" = 10 ] && viz=(--viz "$out/viz/${name}_$size")
    "$bin/localizer" query --map "$dir/map.db" --images "$queries" --out "$dir/poses_k$k.txt" --models "$models" \
      --report "$dir/report_k$k.json" --top-k "$k" --quiet "${viz[@]}" "${query_args[@]}"
  done
}

section "query speed on sacre_coeur (map of all 10, 5 of them as queries)"
mkdir -p "$out/speed/sacre_queries"
for f in $(ls "$sacre"/*.jpg | head -5); do ln -sf "$f" "$out/speed/sacre_queries/"; done
query_args=()
speed sacre_coeur "$sacre" "$out/speed/sacre_queries" 640
speed sacre_coeur "$sacre" "$out/speed/sacre_queries" 1024
done_section speed_sacre_coeur

section "synthetic scene (1024x768, 8 mapping + 5 query images): query speed at 640 and 1024"
scene="$out/scene"
"$bin/make-scene" --out "$scene" --width 1024 --height 768 --mapping 8 --queries 5 --no-depth-preview > /dev/null
query_args=(--intrinsics "$scene/queries_intrinsics.txt")
speed synthetic "$scene/mapping" "$scene/queries" 640 --intrinsics "$scene/intrinsics.txt" --poses "$scene/mapping_poses.txt"
speed synthetic "$scene/mapping" "$scene/queries" 1024 --intrinsics "$scene/intrinsics.txt" --poses "$scene/mapping_poses.txt"
done_section speed_synthetic

section "precision and profiles: INT8 variants, builds, queries and serve per profile on Herz-Jesus-P25 (scripts/profiles.sh)"
"$root/scripts/profiles.sh" "$out/profiles"
done_section profiles

section "ablation on the synthetic scene (640, top-K 10, each stage disabled alone; the full pipeline is the speed run; networks cached after the first)"
mkdir -p "$out/ablation"
cp "$scene/queries_poses.txt" "$out/ablation/gt.txt"
cp "$out/speed/synthetic_640/poses_k10.txt" "$out/ablation/poses_full.txt"
for stage in scw scc multi cluster wransac dcv; do
  "$bin/localizer" query --map "$out/speed/synthetic_640/map.db" --images "$scene/queries" --out "$out/ablation/poses_$stage.txt" \
    --intrinsics "$scene/queries_intrinsics.txt" --models "$models" --report "$out/ablation/report_$stage.json" \
    --disable "$stage" --cache "$out/ablation/cache.sqlite" --quiet
done
done_section ablation

section "scaling: synthetic maps of 50, 200 and 1,000 images (classic features + espnet, 320x240, surveyed poses)"
for n in 50 200 1000; do
  dir="$out/scaling/n$n"
  mkdir -p "$dir"
  "$bin/make-scene" --out "$dir/scene" --seed 5 --mapping "$n" --queries 5 --width 320 --height 240 --supersample 1 \
    --no-depth-preview > /dev/null
  peak "$dir/build_peak.txt" "$bin/mapper" build --images "$dir/scene/mapping" --out "$dir/map.db" --models "$models" \
    --features classic --max-image-size 320 --intrinsics "$dir/scene/intrinsics.txt" --poses "$dir/scene/mapping_poses.txt" \
    --cache "$dir/network_outputs.sqlite" --report "$dir/build.json" --quiet
  "$bin/mapper" inspect "$dir/map.db" --json > "$dir/inspect.json"
  peak "$dir/query_peak.txt" "$bin/localizer" query --map "$dir/map.db" --images "$dir/scene/queries" --out "$dir/poses.txt" \
    --intrinsics "$dir/scene/queries_intrinsics.txt" --models "$models" --report "$dir/report.json" --quiet
  "$bin/localizer" eval --poses "$dir/poses.txt" --gt "$dir/scene/queries_poses.txt" --json > "$dir/eval.json"
  rm -rf "$dir/scene/mapping" "$dir/network_outputs.sqlite"
done
done_section scaling

section "city scale: maps of about 100, 1,000 and 10,000 images tiled from the fast Herz-Jesus-P25 map (scripts/scale_bench.sh)"
SEMLOC_MODELS="$root/../shared/models-xfeat" "$root/scripts/scale_bench.sh" "$out/scale"
rm -f "$out"/scale/map_*.db
done_section scale

section "field page: the browser test's screenshots (tests/tests/field_page.rs; needs scripts/setup_browser.sh)"
mkdir -p "$out/field_page"
(cd "$root" && FIELD_PAGE_SHOTS="$out/field_page" cargo test --release -q -p integration-tests --test field_page) > "$out/field_page/test.txt" 2>&1
done_section field_page

"$bin/bench-report" "$out"
echo "benchmark: total $SECONDS s; report: $out/report.md" >&2
