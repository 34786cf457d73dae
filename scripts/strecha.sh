#!/usr/bin/env bash
# Localization against surveyed ground truth on ../shared/data/strecha (real photos,
# LIDAR-registered cameras in metres). For each scene: a map at the known poses of the
# images whose index (in name order, from 0) % 3 != 1, and the others as queries with
# their calibrated intrinsics; errors in metres and degrees. Prints one Markdown row per
# scene. Network outputs are cached in WORK_DIR, so a second run with other localizer
# settings runs no network.
#
#   scripts/strecha.sh [WORK_DIR] [--max-image-size N] [--scene NAME]... [-- localizer query args...]
#   (defaults: ./strecha, 1024, both scenes)
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
work="${1:-$root/strecha}"
shift || true
size=1024
scenes=()
extra=()
while [ $# -gt 0 ]; do
  case "$1" in
    --max-image-size) size="$2"; shift 2 ;;
    --scene) scenes+=("$2"); shift 2 ;;
    --) shift; extra=("$@"); break ;;
    *) echo "strecha.sh: unknown option $1" >&2; exit 2 ;;
  esac
done
[ ${#scenes[@]} -gt 0 ] || scenes=(fountain-P11 Herz-Jesus-P25)
data="$root/../shared/data/strecha"
models="${SEMLOC_MODELS:-$root/../shared/models}"
bin="$root/target/release"
[ -x "$bin/localizer" ] || (cd "$root" && cargo build --release --workspace --quiet)
mkdir -p "$work"

echo "| scene | (0.05 m, 0.5 deg) % | (0.25 m, 2 deg) % | (0.5 m, 5 deg) % | median position error m | median rotation error deg | missing |"
echo "|---|---|---|---|---|---|---|"
for scene in "${scenes[@]}"; do
  src="$data/$scene"
  [ -d "$src/images" ] || { echo "strecha.sh: no scene $src" >&2; exit 2; }
  dir="$work/$scene"
  rm -rf "$dir/db" "$dir/query" && mkdir -p "$dir/db" "$dir/query"
  : > "$dir/query_poses.txt"
  i=0
  for img in $(ls "$src/images" | sort); do
    if [ $((i % 3)) = 1 ]; then
      ln -s "$src/images/$img" "$dir/query/"
      grep "^$img " "$src/poses.txt" >> "$dir/query_poses.txt"
    else
      ln -s "$src/images/$img" "$dir/db/"
    fi
    i=$((i + 1))
  done
  "$bin/mapper" build --images "$dir/db" --out "$dir/map.db" --models "$models" --features r2d2,disk \
    --max-image-size "$size" --intrinsics "$src/intrinsics.txt" --poses "$src/poses.txt" \
    --cache "$work/network_outputs.sqlite" --quiet
  "$bin/localizer" query --map "$dir/map.db" --images "$dir/query" --out "$dir/poses.txt" \
    --intrinsics "$src/intrinsics.txt" --models "$models" --report "$dir/report.json" \
    --cache "$work/network_outputs.sqlite" --quiet ${extra[@]+"${extra[@]}"}
  "$bin/localizer" eval --poses "$dir/poses.txt" --gt "$dir/query_poses.txt" --thresholds "0.05,0.5;0.25,2;0.5,5" --row "$scene"
done
