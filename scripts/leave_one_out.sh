#!/usr/bin/env bash
# Leave-one-out localization on ../shared/data/sacre_coeur: for each image, a map from
# the other 9 (SfM) and a query of the held-out one. Pseudo ground truth comes from the
# reconstruction of all 10, brought into each map's frame by a 7-DoF similarity fitted
# on the 9 shared cameras (`localizer eval --align-to-map`). Success: rotation error
# <= 2 deg and position error <= 2% of the map's scene scale (median camera-to-point
# distance). Features are cached, so only the first map pays for the networks.
#
# Without --known-intrinsics the query's camera is unknown (no EXIF in these photos): its
# focal and radial distortion are searched on the inliers. With it, each query gets its
# camera as calibrated by the reconstruction of all 10 (`mapper export-intrinsics`), used
# as given unless LOCALIZER_ARGS asks otherwise (`--set focal_tolerance=0.05` refines its
# focal within 5 %, for a camera calibrated by another reconstruction).
#
# With --configs "full -scc ..." (stages disabled one at a time) and --seeds N it prints
# one row per configuration instead of one per image: the folds localized within the bar,
# and the median relative position and rotation errors, each the median over RANSAC seeds
# 0..N-1 with its range.
#
#   LOCALIZER_ARGS="--set focal_tolerance=0.05" scripts/leave_one_out.sh ... passes extra
#   arguments to every `localizer query`.
#
# --reuse-maps keeps the maps of an earlier run in WORK_DIR (COLMAP's SfM differs a
# little from run to run, so comparisons of localizer settings are fairer on one set).
#
# --features and --mapper-args describe the folds' maps (the reference reconstruction of all
# 10 is always r2d2+disk with integer keypoints, as before issue 25 made sub-pixel ones the
# default, so that every method is judged against the same pseudo ground truth).
# --reference sift judges against a reconstruction that shares no feature with any
# extractor of the toolkit instead: plain COLMAP SIFT (scripts/colmap_sift_reference.py);
# the r2d2+disk reference favours r2d2+disk folds, whose maps are built from the same
# features of 9 of its 10 images.
#
#   scripts/leave_one_out.sh [WORK_DIR] [--max-image-size N] [--known-intrinsics]
#       [--configs "full -scc ..."] [--seeds N] [--reuse-maps] [--features a,b] [--mapper-args "..."]
#       [--reference r2d2|sift]
#   (defaults: ./leave_one_out; the folds with the profile's extractors at its size
#   (standard: aliked-n16 at 1024), the reference r2d2,disk at 1024; models: target/models)
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
# shellcheck source=configs.sh
source "$root/scripts/configs.sh"
work="${1:-$root/leave_one_out}"
shift || true
size=""
known=0
configs=""
seeds=1
reuse=0
features=""
mapper_args=""
reference=r2d2
while [ $# -gt 0 ]; do
  case "$1" in
    --max-image-size) size="$2"; shift 2 ;;
    --known-intrinsics) known=1; shift ;;
    --configs) configs="$2"; shift 2 ;;
    --seeds) seeds="$2"; shift 2 ;;
    --reuse-maps) reuse=1; shift ;;
    --features) features="$2"; shift 2 ;;
    --mapper-args) mapper_args="$2"; shift 2 ;;
    --reference) reference="$2"; shift 2 ;;
    *) echo "unknown option $1" >&2; exit 2 ;;
  esac
done
images="$root/../shared/data/sacre_coeur"
models="${SEMLOC_MODELS:-$root/target/models}"
bin="$root/target/release"
mkdir -p "$work"
[ -x "$bin/localizer" ] || (cd "$root" && cargo build --release --workspace --quiet)
common=(--models "$models" --cache "$work/network_outputs.sqlite" --quiet)
tag="$(echo "$features $mapper_args" | tr -c 'A-Za-z0-9,\n' '_')"

[ "$reuse" = 1 ] && [ -f "$work/full.db" ] || "$bin/mapper" build --images "$images" --out "$work/full.db" --features r2d2,disk --profile accurate --max-image-size "${size:-1024}" --subpixel false "${common[@]}"
"$bin/mapper" export-poses "$work/full.db" --out "$work/full_poses.txt"
case "$reference" in
  r2d2) truth="$work/full_poses.txt" ;;
  sift)
    truth="$work/sift_poses.txt"
    [ -f "$truth" ] || "$root/.venv/bin/python" "$root/scripts/colmap_sift_reference.py" --images "$images" --work "$work/sift_reference" --out "$truth" 2> "$work/sift_reference.log" \
      || { tail -n 3 "$work/sift_reference.log" >&2; exit 1; } ;;
  *) echo "leave_one_out.sh: --reference takes r2d2 or sift, not '$reference'" >&2; exit 2 ;;
esac
query_intrinsics=()
if [ "$known" = 1 ]; then
  "$bin/mapper" export-intrinsics "$work/full.db" --out "$work/full_intrinsics.txt"
  query_intrinsics=(--intrinsics "$work/full_intrinsics.txt")
fi

# The maps of the folds, built once.
folds=()
for img in "$images"/*.jpg; do
  name="$(basename "$img")"
  fold="$work/fold_${name%.jpg}"
  rm -rf "$fold/db" "$fold/query" && mkdir -p "$fold/db" "$fold/query"
  for other in "$images"/*.jpg; do
    [ "$other" = "$img" ] || ln -s "$other" "$fold/db/"
  done
  ln -s "$img" "$fold/query/"
  # shellcheck disable=SC2086
  [ "$reuse" = 1 ] && [ -f "$fold/map_$tag.db" ] || "$bin/mapper" build --images "$fold/db" --out "$fold/map_$tag.db" ${features:+--features "$features"} ${size:+--max-image-size "$size"} "${common[@]}" $mapper_args
  folds+=("$fold")
done

# One query of one fold with extra localizer arguments; prints `position rotation`
# (relative position error, degrees; `nan nan` when not localized).
localize_fold() {
  local fold="$1" out="$2"; shift 2
  "$bin/localizer" query --map "$fold/map_$tag.db" --images "$fold/query" --out "$out" --cache "$work/network_outputs.sqlite" \
    --models "$models" --report "${out%.txt}.json" ${query_intrinsics[@]+"${query_intrinsics[@]}"} ${LOCALIZER_ARGS:-} --quiet "$@"
  local judged
  # A map that shares fewer than 3 registered images with the reference cannot be
  # brought into its frame: its fold counts as not localized.
  if ! judged="$("$bin/localizer" eval --poses "$out" --gt "$truth" --align-to-map "$fold/map_$tag.db" --relative --thresholds "0.02,2" --json)"; then
    echo "leave_one_out.sh: $(basename "$fold"): its map cannot be aligned to the reference; the fold counts as not localized" >&2
    echo "nan nan"
    return 0
  fi
  printf '%s\n' "$judged" \
    | awk -F': ' '/"median_position_error_m"/ {gsub(/[ ,]/, "", $2); p = $2} /"median_rotation_error_deg"/ {gsub(/[ ,]/, "", $2); r = $2} END {print (p == "" || p == "null" ? "nan" : p), (r == "" || r == "null" ? "nan" : r)}'
}

if [ -z "$configs" ]; then
  echo "| held-out image | within (2% of scene, 2 deg) | position error / scene scale | rotation error deg |"
  echo "|---|---|---|---|"
  ok=0
  for fold in "${folds[@]}"; do
    read -r pos rot < <(localize_fold "$fold" "$fold/poses_$tag.txt")
    verdict="$(awk -v p="$pos" -v r="$rot" 'BEGIN {print (p != "nan" && p <= 0.02 && r <= 2) ? "yes" : "no"}')"
    [ "$verdict" = yes ] && ok=$((ok + 1))
    echo "| $(basename "${fold#*fold_}").jpg | $verdict | $pos | $rot |"
  done
  echo
  echo "localized within (2% of scene scale, 2 deg): $ok of ${#folds[@]}"
  exit 0
fi

echo "| configuration | folds within (2% of scene, 2 deg) of ${#folds[@]} | median position error / scene scale | median rotation error deg |"
echo "|---|---|---|---|"
for cfg in $configs; do
  config_to_args "$cfg"
  per_seed=""
  for seed in $(seq 0 $((seeds - 1))); do
    errors=""
    for fold in "${folds[@]}"; do
      errors+="$(localize_fold "$fold" "$fold/poses_${tag}_${cfg}_s$seed.txt" --set "seed=$seed" ${config_args[@]+"${config_args[@]}"})"$'\n'
    done
    # Per seed: folds within the bar, median position and rotation errors (a fold not
    # localized counts as an infinite error).
    per_seed+="$(printf '%s' "$errors" | awk '
      { p = ($1 == "nan") ? 1e9 : $1; r = ($2 == "nan") ? 1e9 : $2; n++; P[n] = p; R[n] = r; if (p <= 0.02 && r <= 2) ok++ }
      function med(A, n,   i, j, t) { for (i = 2; i <= n; i++) for (j = i; j > 1 && A[j-1] > A[j]; j--) { t = A[j]; A[j] = A[j-1]; A[j-1] = t }
                                     return (n % 2) ? A[(n+1)/2] : (A[n/2] + A[n/2+1]) / 2 }
      END { printf "%d %.4f %.3f\n", ok, med(P, n), med(R, n) }')"$'\n'
  done
  # Over the seeds: median [min-max] of each figure.
  printf '%s' "$per_seed" | awk -v name="$cfg" '
    { n++; for (c = 1; c <= 3; c++) V[c, n] = $c }
    function cell(c, digits,   i, j, t, A, lo, hi, m) {
      for (i = 1; i <= n; i++) A[i] = V[c, i]
      for (i = 2; i <= n; i++) for (j = i; j > 1 && A[j-1] > A[j]; j--) { t = A[j]; A[j] = A[j-1]; A[j-1] = t }
      m = (n % 2) ? A[(n+1)/2] : (A[n/2] + A[n/2+1]) / 2; lo = sprintf("%." digits "f", A[1]); hi = sprintf("%." digits "f", A[n])
      return (lo == hi) ? sprintf("%." digits "f", m) : sprintf("%." digits "f [%s-%s]", m, lo, hi) }
    END { printf "| %s | %s | %s | %s |\n", name, cell(1, 0), cell(2, 4), cell(3, 3) }'
done
