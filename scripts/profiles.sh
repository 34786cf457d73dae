#!/usr/bin/env bash
# Float against INT8, and the `accurate` profile against `fast`, on real photos:
# 1. scripts/quantize_models.py writes the INT8 variants of ../shared/models (calibrated on
#    sacre_coeur, not on the photos measured below), with each network's float and INT8
#    time and parity (OUT/models/quantization_report.json);
# 2. a 20-image map of Herz-Jesus-P25 (the images whose index % 5 != 2, at their surveyed
#    poses) built at 1024 px with each profile, from empty caches (OUT/build_PROFILE.json:
#    seconds per stage);
# 3. the other 5 photos queried with each profile at 640 and 1024 px against the accurate
#    map (and at 1024 against the fast map), without a cache, so that the timings are the
#    networks' own (OUT/query_SIZE_PROFILE[_fastmap].json, and their eval).
# `bench-report` turns these into a table and a stacked bar of the per-stage time.
#
#   scripts/profiles.sh [OUT_DIR]     (default: ./profiles; about 20 minutes here)
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
# shellcheck source=split_images.sh
source "$root/scripts/split_images.sh"
out="${1:-$root/profiles}"
shared_models="${SEMLOC_MODELS:-$root/../shared/models}"
scene="$root/../shared/data/strecha/Herz-Jesus-P25"
bin="$root/target/release"
[ -x "$root/.venv/bin/python" ] || { echo "profiles: run scripts/setup.sh first (no .venv)" >&2; exit 1; }
[ -x "$bin/localizer" ] || (cd "$root" && cargo build --release --workspace --quiet)
mkdir -p "$out"
out="$(cd "$out" && pwd)"
models="$out/models"

if [ ! -f "$models/models.toml" ]; then
  "$root/.venv/bin/python" "$root/scripts/quantize_models.py" --models "$shared_models" --out "$models" \
    --images "$root/../shared/data/sacre_coeur" > "$out/quantize.txt" 2> "$out/quantize.log"
fi

split_images "$scene/images" "$out/db" "$out/query" 5 2 "$scene/poses.txt" "$out/query_poses.txt"

build() {  # build PROFILE SIZE MAP: a map from an empty cache, its report beside it
  rm -f "$out/cache_$1_$2.sqlite"
  "$bin/mapper" build --images "$out/db" --out "$3" --models "$models" --max-image-size "$2" --profile "$1" \
    --intrinsics "$scene/intrinsics.txt" --poses "$scene/poses.txt" --cache "$out/cache_$1_$2.sqlite" \
    --report "${3%.db}.json" --quiet
  rm -f "$out/cache_$1_$2.sqlite"
}
query() {  # query MAP PROFILE NAME
  "$bin/localizer" query --map "$1" --images "$out/query" --out "$out/$3.txt" --intrinsics "$scene/intrinsics.txt" \
    --models "$models" --profile "$2" --report "$out/$3.json" --quiet 2> "$out/$3.log"
  "$bin/localizer" eval --poses "$out/$3.txt" --gt "$out/query_poses.txt" --thresholds "0.05,0.5;0.25,2;0.5,5" --json > "$out/$3_eval.json"
}

build accurate 1024 "$out/build_accurate.db"
build fast 1024 "$out/build_fast.db"
build accurate 640 "$out/map_640.db"
for profile in accurate fast; do
  query "$out/build_accurate.db" "$profile" "query_1024_$profile"
  query "$out/map_640.db" "$profile" "query_640_$profile"
done
query "$out/build_fast.db" fast "query_1024_fast_fastmap"
echo "profiles: results in $out" >&2
