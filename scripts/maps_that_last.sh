#!/usr/bin/env bash
# Maps that last, on real photos with surveyed cameras: ../shared/data/strecha/Herz-Jesus-P25
# (25 photos, cameras registered to a LIDAR scan, metres), r2d2+disk, espnet, pydnet, 1024 px.
#
# 1. `mapper align`: an SfM map of all 25 photos (no poses; the calibrated intrinsics used
#    as given) aligned to 5 surveyed cameras; the other 20 cameras against the survey,
#    with the extent of the 25 surveyed cameras (their bounding-box diagonal) for scale.
# 2. `mapper build --from-colmap`: that map exported as a COLMAP model and rebuilt from it;
#    the rebuilt poses against the model's.
# 3. `mapper update`: an SfM map of 20 photos updated with the other 5. The 20 kept poses
#    must be unchanged; the updated map and a full SfM map of the 25, each aligned to the
#    survey on the 20 photos they share, give the 5 new cameras against the survey. The
#    stage times of the update, of the build of 20 and of a full rebuild of the 25 come
#    from their reports (all with the network outputs cached by the first build).
#
#   scripts/maps_that_last.sh [WORK_DIR]   (default ./maps_that_last)
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
# shellcheck source=split_images.sh
source "$root/scripts/split_images.sh"
work="$(mkdir -p "${1:-$root/maps_that_last}" && cd "${1:-$root/maps_that_last}" && pwd)"
scene="${SEMLOC_SHARED_DIR:-$root/../shared}/data/strecha/Herz-Jesus-P25"
models="${SEMLOC_SHARED_DIR:-$root/../shared}/models"
mapper="$root/target/release/mapper"
localizer="$root/target/release/localizer"
[ -x "$mapper" ] || { echo "maps_that_last: build first (scripts/setup.sh)" >&2; exit 1; }
cd "$work"

surveyed5="0000.jpg 0006.jpg 0012.jpg 0018.jpg 0024.jpg"
# The 5 new photos are those whose index % 5 == 2 (0002, 0007, 0012, 0017, 0022).
split_images "$scene/images" old20 new5 5 2 "$scene/poses.txt" new5_gt.txt
new="$(ls new5 | tr '\n' ' ' | sed 's/ $//')"
rm -rf all25 && mkdir -p all25
for f in "$scene"/images/*.jpg; do ln -s "$f" all25/; done
pick() { grep -E "^($(echo "$1" | tr ' ' '|' | sed 's/\./\\./g')) " "$2"; }
drop() { grep -v -E "^($(echo "$1" | tr ' ' '|' | sed 's/\./\\./g')) " "$2"; }
build() { "$mapper" build --images "$1" --intrinsics "$scene/intrinsics.txt" --models "$models" --out "$2" --report "$2.json" --quiet; }
seconds() { grep -o "\"$2\": [0-9.]*" "$1" | head -n1 | awk '{printf "%.1f", $2}'; }

echo "## 1. mapper align: SfM map of 25, aligned to 5 surveyed cameras ($surveyed5)"
build all25 all25.db
"$mapper" align all25.db --poses "$scene/poses.txt" --out all25_everything.db --json > align_all25.json
extent="$(grep -o '"reference_extent": [0-9.e+-]*' align_all25.json | awk '{print $2}')"
pick "$surveyed5" "$scene/poses.txt" > surveyed5.txt
"$mapper" align all25.db --poses surveyed5.txt --out aligned.db
"$mapper" export-poses aligned.db --out aligned_poses.txt
drop "$surveyed5" "$scene/poses.txt" > others_gt.txt
echo "the other 20 cameras against the survey (extent of the 25 surveyed cameras: $extent m):"
"$localizer" eval --poses aligned_poses.txt --gt others_gt.txt --thresholds "0.01,0.1;0.05,0.5"

echo
echo "## 2. mapper build --from-colmap on the map's exported COLMAP model"
"$mapper" export-colmap all25.db --out all25_colmap
"$mapper" build --images all25 --from-colmap all25_colmap --models "$models" --out from_colmap.db --report from_colmap.db.json --quiet
"$mapper" export-poses all25.db --out all25_poses.txt
"$mapper" export-poses from_colmap.db --out from_colmap_poses.txt
echo "identical pose lines: $(comm -12 <(sort all25_poses.txt) <(sort from_colmap_poses.txt) | wc -l) of $(wc -l < all25_poses.txt)"
"$localizer" eval --poses from_colmap_poses.txt --gt all25_poses.txt --thresholds "1e-9,1e-9"

echo
echo "## 3. mapper update: a map of 20 updated with $new"
build old20 old20.db
"$mapper" update old20.db --add new5 --models "$models" --intrinsics "$scene/intrinsics.txt" --out updated.db --report updated.json --quiet
"$mapper" export-poses old20.db --out old20_poses.txt
"$mapper" export-poses updated.db --out updated_poses.txt
echo "kept poses identical: $(comm -12 <(sort old20_poses.txt) <(sort updated_poses.txt) | wc -l) of $(wc -l < old20_poses.txt) lines"
drop "$new" "$scene/poses.txt" > old20_gt.txt
for map in updated all25; do
  "$mapper" align "$map.db" --poses old20_gt.txt --out "${map}_surveyed.db" > /dev/null
  "$mapper" export-poses "${map}_surveyed.db" --out "${map}_surveyed_poses.txt"
  echo "$map: the 5 new cameras against the survey"
  "$localizer" eval --poses "${map}_surveyed_poses.txt" --gt new5_gt.txt --thresholds "0.01,0.1;0.05,0.5"
done
# The full rebuild again, now that every network output is cached like the update's.
build all25 all25_rebuilt.db
echo
echo "| run (network outputs cached) | features | matching | COLMAP | total (s) |"
echo "|---|---|---|---|---|"
for r in old20.db.json all25_rebuilt.db.json updated.json; do
  echo "| ${r%%.*} | $(seconds $r features) | $(seconds $r matching) | $(seconds $r COLMAP) | $(seconds $r total_seconds) |"
done
