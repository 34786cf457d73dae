#!/usr/bin/env bash
# Leave-one-out localization on ../shared/data/sacre_coeur: for each image, a map from
# the other 9 (SfM) and a query of the held-out one. Pseudo ground truth comes from the
# reconstruction of all 10, brought into each map's frame by a 7-DoF similarity fitted
# on the 9 shared cameras (`localizer eval --align-to-map`). Success: rotation error
# <= 2 deg and position error <= 2% of the map's scene scale (median camera-to-point
# distance). Features are cached, so only the first map pays for the networks.
#
# With --known-intrinsics, each query gets its camera as calibrated by the reconstruction
# of all 10 (`mapper export-intrinsics`), its focal refined within the localizer's
# focal_tolerance (5% by default; pass `--set focal_tolerance=0` through LOCALIZER_ARGS
# to hold it fixed); without it the query's focal length is unknown and searched on the
# inliers (no EXIF in these photos), with no lens distortion.
#
#   LOCALIZER_ARGS="--set focal_tolerance=0" scripts/leave_one_out.sh ... passes extra
#   arguments to every `localizer query`.
#
#   scripts/leave_one_out.sh [WORK_DIR] [--max-image-size N] [--known-intrinsics]
#   (defaults: ./leave_one_out, 1024)
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
work="${1:-$root/leave_one_out}"
shift || true
size=1024
known=0
while [ $# -gt 0 ]; do
  case "$1" in
    --max-image-size) size="$2"; shift 2 ;;
    --known-intrinsics) known=1; shift ;;
    *) echo "unknown option $1" >&2; exit 2 ;;
  esac
done
images="$root/../shared/data/sacre_coeur"
models="${SEMLOC_MODELS:-$root/../shared/models}"
bin="$root/target/release"
mkdir -p "$work"
[ -x "$bin/localizer" ] || (cd "$root" && cargo build --release --workspace --quiet)
common=(--models "$models" --features r2d2,disk --max-image-size "$size" --cache "$work/network_outputs.sqlite" --quiet)

"$bin/mapper" build --images "$images" --out "$work/full.db" "${common[@]}"
"$bin/mapper" export-poses "$work/full.db" --out "$work/full_poses.txt"
query_intrinsics=()
if [ "$known" = 1 ]; then
  "$bin/mapper" export-intrinsics "$work/full.db" --out "$work/full_intrinsics.txt"
  query_intrinsics=(--intrinsics "$work/full_intrinsics.txt")
fi

echo "| held-out image | within (2% of scene, 2 deg) | position error / scene scale | rotation error deg | missing |"
echo "|---|---|---|---|---|"
ok=0; total=0
for img in "$images"/*.jpg; do
  name="$(basename "$img")"
  fold="$work/fold_${name%.jpg}"
  rm -rf "$fold" && mkdir -p "$fold/db" "$fold/query"
  for other in "$images"/*.jpg; do
    [ "$other" = "$img" ] || ln -s "$other" "$fold/db/"
  done
  ln -s "$img" "$fold/query/"
  "$bin/mapper" build --images "$fold/db" --out "$fold/map.db" "${common[@]}"
  "$bin/localizer" query --map "$fold/map.db" --images "$fold/query" --out "$fold/poses.txt" \
    --models "$models" --report "$fold/report.json" "${query_intrinsics[@]}" ${LOCALIZER_ARGS:-} --quiet
  row="$("$bin/localizer" eval --poses "$fold/poses.txt" --gt "$work/full_poses.txt" \
    --align-to-map "$fold/map.db" --relative --thresholds "0.02,2" --row "$name")"
  # row: | name | recall% | median pos | median rot | missing |
  pct="$(echo "$row" | awk -F'|' '{gsub(/ /,"",$3); print $3}')"
  pos="$(echo "$row" | awk -F'|' '{print $4}')"; rot="$(echo "$row" | awk -F'|' '{print $5}')"; miss="$(echo "$row" | awk -F'|' '{print $6}')"
  verdict=no; if [ "$pct" = "100.0" ]; then verdict=yes; ok=$((ok + 1)); fi
  total=$((total + 1))
  echo "| $name | $verdict |$pos|$rot|$miss|"
done
echo
echo "localized within (2% of scene scale, 2 deg): $ok of $total"
