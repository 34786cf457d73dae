#!/usr/bin/env bash
# What changed, checked where the answer is known (`mapper changes`):
#
# 1. The synthetic street, seeds 7, 8 and 9 (or --seeds "..."): a map of the first
#    survey at its surveyed poses, updated with the second survey (two facades repainted,
#    listed in its changes.json; cars moved). `change-audit` gives, per facade, the
#    points asked about, the fraction vanished and whether it was reported (at least half
#    of its asked points in changed areas), against the truth. The same update with the
#    second survey's poses given (`--poses`: the new images placed at them, not registered
#    by SfM), audited too. Then the second survey's queries localized against both updated
#    maps and against a full rebuild from both surveys (at their surveyed poses), each
#    with RANSAC seeds 0-2.
# 2. Real photos of unchanged scenes, where no change should be reported: an SfM map of
#    part of each set updated with the rest (the images whose index % 4 == 1):
#    ../shared/data/strecha/Herz-Jesus-P25 and fountain-P11 (their calibrated intrinsics,
#    used as given), and ../shared/data/sacre_coeur (tourist photos, EXIF focal).
#
#   scripts/changes_check.sh [WORK_DIR] [--seeds "7 8 9"] [--no-real]   (default ./changes_check)
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
# shellcheck source=split_images.sh
source "$root/scripts/split_images.sh"
work_arg="$root/changes_check"
seeds="7 8 9"
real=1
while [ $# -gt 0 ]; do
  case "$1" in
    --seeds) seeds="$2"; shift 2 ;;
    --no-real) real=0; shift ;;
    *) work_arg="$1"; shift ;;
  esac
done
work="$(mkdir -p "$work_arg" && cd "$work_arg" && pwd)"
data="${SEMLOC_SHARED_DIR:-$root/../shared}/data"
models="${SEMLOC_SHARED_DIR:-$root/../shared}/models"
bin="$root/target/release"
[ -x "$bin/mapper" ] && [ -x "$bin/change-audit" ] || { echo "changes_check: build first (scripts/setup.sh)" >&2; exit 1; }
cd "$work"

echo "## 1. Synthetic street: survey 1 map updated with survey 2"
for seed in $seeds; do
  d="street_$seed"
  mkdir -p "$d"
  "$bin/make-scene" --out "$d/survey1" --seed "$seed" --no-depth-preview > /dev/null
  "$bin/make-scene" --out "$d/survey2" --seed "$seed" --survey 2 --no-depth-preview > /dev/null
  "$bin/mapper" build --images "$d/survey1/mapping" --intrinsics "$d/survey1/intrinsics.txt" --poses "$d/survey1/mapping_poses.txt" --models "$models" --out "$d/map.db" --cache "$d/cache.db" --quiet
  "$bin/mapper" update "$d/map.db" --add "$d/survey2/mapping" --intrinsics "$d/survey2/intrinsics.txt" --models "$models" --out "$d/updated.db" --cache "$d/cache.db" --changes "$d/changes" --quiet
  "$bin/mapper" update "$d/map.db" --add "$d/survey2/mapping" --intrinsics "$d/survey2/intrinsics.txt" --poses "$d/survey2/mapping_poses.txt" --models "$models" --out "$d/updated_at_poses.db" --cache "$d/cache.db" --changes "$d/changes_at_poses" --quiet
  echo "### seed $seed"
  "$bin/change-audit" --map "$d/map.db" --changes "$d/changes/changes.json" --scene "$d/survey2"
  echo "with the second survey's poses given:"
  "$bin/change-audit" --map "$d/map.db" --changes "$d/changes_at_poses/changes.json" --scene "$d/survey2" | tail -n 1
  rm -rf "$d/both" && mkdir -p "$d/both"
  for f in "$d"/survey1/mapping/*.png "$d"/survey2/mapping/*.png; do ln -s "$work/$f" "$d/both/"; done
  cat "$d/survey1/mapping_poses.txt" "$d/survey2/mapping_poses.txt" > "$d/both_poses.txt"
  cat "$d/survey1/intrinsics.txt" "$d/survey2/intrinsics.txt" > "$d/both_intrinsics.txt"
  "$bin/mapper" build --images "$d/both" --intrinsics "$d/both_intrinsics.txt" --poses "$d/both_poses.txt" --models "$models" --out "$d/rebuilt.db" --cache "$d/cache.db" --quiet
  for map in updated updated_at_poses rebuilt; do
    runs=()
    for s in 0 1 2; do
      "$bin/localizer" query --map "$d/$map.db" --images "$d/survey2/queries" --intrinsics "$d/survey2/queries_intrinsics.txt" --models "$models" \
        --out "$d/poses_${map}_s$s.txt" --set "seed=$s" --cache "$d/query_cache.db" --quiet
      runs+=("$d/poses_${map}_s$s.txt")
    done
    "$bin/localizer" eval --poses "${runs[@]}" --gt "$d/survey2/queries_poses.txt" --thresholds "0.05,0.5;0.25,2;0.5,5" --row="seed $seed, survey-2 queries against the ${map//_/ } map"
  done
done

[ "$real" = 1 ] || exit 0
echo
echo "## 2. Unchanged real scenes: an SfM map updated with the images whose index % 4 == 1"
for set in strecha/Herz-Jesus-P25 strecha/fountain-P11 sacre_coeur; do
  name="$(basename "$set")"
  src="$data/$set"
  images="$src"
  intrinsics=()
  if [ -d "$src/images" ]; then images="$src/images"; intrinsics=(--intrinsics "$src/intrinsics.txt"); fi
  split_images "$images" "$name/map_images" "$name/new_images" 4 1
  "$bin/mapper" build --images "$name/map_images" "${intrinsics[@]}" --models "$models" --out "$name/map.db" --cache "$name/cache.db" --quiet
  "$bin/mapper" update "$name/map.db" --add "$name/new_images" "${intrinsics[@]}" --models "$models" --out "$name/updated.db" --cache "$name/cache.db" --changes "$name/changes" --quiet
  echo "### $name"
  "$bin/mapper" changes "$name/map.db" "$name/updated.db" | grep -E "^(compared|[0-9]+ changed areas|changed area)"
done
