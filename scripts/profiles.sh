#!/usr/bin/env bash
# The profiles side by side on real photos, from one run: `standard` (the default: ALIKED
# n16 at 1024 px, segmentation at 512 px), `accurate` (r2d2+disk, float), `int8`
# (r2d2+disk, their INT8 variants where they keep parity and save time) and `fast`
# (XFeat at 1280 px, segmentation at 512 px), plus `fast` at 1024 px:
# 1. scripts/quantize_models.py writes the INT8 variants of r2d2, disk, espnet and pydnet
#    of the project's models directory (target/models, written by scripts/setup.sh;
#    calibrated on sacre_coeur, not on the photos measured below),
#    with each network's float and INT8 time and parity (OUT/models/quantization_report.json);
#    OUT/models is the catalog every step below uses;
# 2. a 20-image map of Herz-Jesus-P25 (the images whose index % 5 != 2, at their surveyed
#    poses) built with each profile from an empty cache (OUT/build_NAME.json: seconds per stage);
# 3. the other 5 photos queried with each profile against its own map, without a cache, so
#    that the timings are the networks' own (OUT/query_NAME.json, and its eval);
# 4. `localizer serve` on the standard map: the 5 photos posted one after the other, 3
#    rounds, nothing queued (OUT/serve_standard.txt: milliseconds per request, p50 last).
# `bench-report` turns these into tables and a stacked bar of the per-stage time.
#
#   scripts/profiles.sh [OUT_DIR] [--only "standard accurate ..."]
#   (default: ./profiles, every run: standard accurate int8 fast fast_1024; about 45
#   minutes on 2 AVX2 cores; the service runs when standard does)
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
# shellcheck source=split_images.sh
source "$root/scripts/split_images.sh"
out="${1:-$root/profiles}"
shift || true
runs="standard accurate int8 fast fast_1024"
while [ $# -gt 0 ]; do
  case "$1" in
    --only) runs="$2"; shift 2 ;;
    *) echo "profiles: unknown option $1" >&2; exit 2 ;;
  esac
done
for name in $runs; do
  case "$name" in standard|accurate|int8|fast|fast_1024) ;; *) echo "profiles: --only names standard, accurate, int8, fast or fast_1024, not '$name'" >&2; exit 2 ;; esac
done
shared_models="${SEMLOC_MODELS:-$root/target/models}"
scene="$root/../shared/data/strecha/Herz-Jesus-P25"
bin="$root/target/release"
[ -x "$root/.venv/bin/python" ] || { echo "profiles: run scripts/setup.sh first (no .venv)" >&2; exit 1; }
[ -x "$bin/localizer" ] || (cd "$root" && cargo build --release --workspace --quiet)
command -v curl > /dev/null || { echo "profiles: the serve measurement needs curl" >&2; exit 1; }
mkdir -p "$out"
out="$(cd "$out" && pwd)"
models="$out/models"

if [ ! -f "$models/models.toml" ] && [[ " $runs " == *" int8 "* ]]; then
  "$root/.venv/bin/python" "$root/scripts/quantize_models.py" --models "$shared_models" --out "$models" --only r2d2,disk,espnet,pydnet \
    --images "$root/../shared/data/sacre_coeur" > "$out/quantize.txt" 2> "$out/quantize.log"
fi

# Without the int8 run the project's models directory serves every profile as it is.
[ -f "$models/models.toml" ] || models="$shared_models"

split_images "$scene/images" "$out/db" "$out/query" 5 2 "$scene/poses.txt" "$out/query_poses.txt"

build() {  # build NAME PROFILE [mapper args...]: a map from an empty cache, its report beside it
  local name=$1 profile=$2
  shift 2
  rm -f "$out/cache_$name.sqlite"
  "$bin/mapper" build --images "$out/db" --out "$out/build_$name.db" --models "$models" --profile "$profile" \
    --intrinsics "$scene/intrinsics.txt" --poses "$scene/poses.txt" --cache "$out/cache_$name.sqlite" \
    --report "$out/build_$name.json" --quiet "$@"
  rm -f "$out/cache_$name.sqlite"
}
query() {  # query NAME PROFILE: the 5 photos against map NAME, no cache
  "$bin/localizer" query --map "$out/build_$1.db" --images "$out/query" --out "$out/query_$1.txt" --intrinsics "$scene/intrinsics.txt" \
    --models "$models" --profile "$2" --report "$out/query_$1.json" --quiet 2> "$out/query_$1.log"
  "$bin/localizer" eval --poses "$out/query_$1.txt" --gt "$out/query_poses.txt" --thresholds "0.05,0.5;0.25,2;0.5,5" --json > "$out/query_$1_eval.json"
}

for name in $runs; do
  case "$name" in
    fast_1024) build fast_1024 fast --max-image-size 1024 ;;
    *) build "$name" "$name" ;;
  esac
done
for name in $runs; do
  query "$name" "${name%_1024}"
done
[[ " $runs " == *" standard "* ]] || exit 0

# The service: one request at a time, each waiting for the previous answer.
port=$((20000 + RANDOM % 20000))
"$bin/localizer" serve --map "$out/build_standard.db" --models "$models" --intrinsics "$scene/intrinsics.txt" \
  --listen "127.0.0.1:$port" 2> "$out/serve_standard.log" &
server=$!
trap 'kill $server 2> /dev/null || true' EXIT
for _ in $(seq 1 120); do curl -sf "http://127.0.0.1:$port/health" > /dev/null && break; sleep 1; done
: > "$out/serve_standard.txt"
for round in 1 2 3; do
  for img in "$out"/query/*; do
    curl -s -o "$out/serve_answer.json" -w "%{time_total}\n" -X POST -H "Content-Type: image/jpeg" -H "X-Image-Name: $(basename "$img")" \
      --data-binary @"$img" "http://127.0.0.1:$port/localize" | awk -v r="$round" -v n="$(basename "$img")" '{printf "%s %s %.1f\n", r, n, 1000 * $1}' >> "$out/serve_standard.txt"
  done
done
kill "$server"
wait "$server" 2> /dev/null || true
trap - EXIT
sort -n -k3 "$out/serve_standard.txt" | awk '{v[NR] = $3} END {printf "p50 %.1f\n", (NR % 2) ? v[(NR + 1) / 2] : (v[NR / 2] + v[NR / 2 + 1]) / 2}' >> "$out/serve_standard.txt"
echo "profiles: results in $out (serve $(tail -n1 "$out/serve_standard.txt") ms)" >&2
