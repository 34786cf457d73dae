#!/usr/bin/env bash
# Localization against surveyed ground truth on ../shared/data/strecha (real photos,
# LIDAR-registered cameras in metres). For each scene: a map at the known poses of the
# images whose index (in name order, from 0) % 3 != 1, and the others as queries with
# their calibrated intrinsics; errors in metres and degrees against the survey.
#
# Prints one Markdown row per scene and configuration: `full` (the defaults) or
# `-STAGE` (the defaults with that stage disabled), `plain` (the paper's plain SCC and DCV
# rules) and their combinations (scripts/configs.sh); with --seeds N each configuration runs
# with RANSAC seeds 0..N-1 and every figure is the median over the seeds with its range.
# Network outputs are cached in WORK_DIR, so only the first run of a scene runs networks.
# With --peer, a row per scene for the peer on the same split: plain COLMAP SIFT through
# pycolmap at full resolution, exhaustive matching, estimate_and_refine_absolute_pose
# (scripts/colmap_sift_peer.py), with the same seeds; SIFT is extracted and matched once
# per scene, the other seeds and splits reuse that database (the same poses).
# --peer-max-image-size N makes the peer detect on copies of at most N pixels a side
# (default: the photos' own size); its files are then WORK_DIR/SCENE/peer_N_sSEED.
#
# With --uncalibrated, the intrinsics are withheld, as for photos of unknown cameras: each
# map is reconstructed by SfM from its photos alone (`mapper build` without --intrinsics or
# --poses: COLMAP calibrates the camera), then brought into the survey's frame by the
# similarity that best fits its cameras to their surveyed centres (`mapper align --poses`,
# its residuals in WORK_DIR/.../map_TAG_align.json), and the queries are localized without
# intrinsics (their focal searched). Errors are then in the survey's metres as before; a
# second table gives each map's camera error against the survey after the fit.
#
# With --timing, each configuration also runs once more without the cache, so that the
# networks run, and a second table gives the median seconds per stage over every scene's
# queries (`localizer timings`).
#
# --split M:R makes the images whose index % M == R the queries (default 3:1, the
# protocol; another remainder gives a second set of queries for choosing settings).
# Several splits, e.g. --split "3:0 3:1 3:2" (every image a query once), run one after
# the other, each with its own map, and add a row per scene and configuration that
# pools the queries of all of them: a median over 11 and 25 queries instead of 4 and 8.
# The protocol split keeps WORK_DIR/SCENE; any other split works in
# WORK_DIR/SCENE/split_M_R. The network cache is shared.
#
#   scripts/strecha.sh [WORK_DIR] [--max-image-size N] [--scene NAME]... [--seeds N]
#       [--configs "full -scc ..."] [--features a,b] [--mapper-args "..."] [--peer]
#       [--peer-max-image-size N]
#       [--split "M:R ..."] [--uncalibrated] [--timing] [-- localizer query args...]
#   (defaults: ./strecha, the project's models directory target/models (SEMLOC_MODELS
#   overrides), the profile's extractors and size (--mapper-args "--profile P" and
#   -- --profile P; standard: aliked-n16 at 1024), both scenes, 1 seed, full, 3:1)
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
# shellcheck source=configs.sh
source "$root/scripts/configs.sh"
# shellcheck source=split_images.sh
source "$root/scripts/split_images.sh"
work="${1:-$root/strecha}"
shift || true
size=""
scenes=()
seeds=1
configs="full"
features=""
mapper_args=""
peer=0
peer_size=""
protocol_split="3:1"
split="$protocol_split"
timing=0
uncalibrated=0
extra=()
while [ $# -gt 0 ]; do
  case "$1" in
    --max-image-size) size="$2"; shift 2 ;;
    --scene) scenes+=("$2"); shift 2 ;;
    --seeds) seeds="$2"; shift 2 ;;
    --configs) configs="$2"; shift 2 ;;
    --features) features="$2"; shift 2 ;;
    --mapper-args) mapper_args="$2"; shift 2 ;;
    --peer) peer=1; shift ;;
    --peer-max-image-size) peer_size="$2"; shift 2 ;;
    --split) split="$2"; shift 2 ;;
    --timing) timing=1; shift ;;
    --uncalibrated) uncalibrated=1; shift ;;
    --) shift; extra=("$@"); break ;;
    *) echo "strecha.sh: unknown option $1" >&2; exit 2 ;;
  esac
done
[ ${#scenes[@]} -gt 0 ] || scenes=(fountain-P11 Herz-Jesus-P25)
if [ "$peer" = 1 ] && [ "$uncalibrated" = 1 ]; then
  echo "strecha.sh: --peer runs COLMAP SIFT with the survey's intrinsics; it does not combine with --uncalibrated" >&2; exit 2
fi
if [ -n "$peer_size" ] && ! [[ "$peer_size" =~ ^[0-9]+$ && "$peer_size" -ge 16 ]]; then
  echo "strecha.sh: --peer-max-image-size wants a number of pixels of at least 16, got '$peer_size'" >&2; exit 2
fi
read -r -a splits <<< "$split"
for sp in "${splits[@]}"; do
  if ! [[ "$sp" =~ ^[0-9]+:[0-9]+$ ]] || [ "${sp%:*}" -lt 2 ] || [ "${sp#*:}" -ge "${sp%:*}" ]; then
    echo "strecha.sh: --split wants M:R with M >= 2 and R < M, got '$sp'" >&2; exit 2
  fi
done
if [ "$(printf '%s\n' "${splits[@]}" | sort -u | wc -l)" != ${#splits[@]} ]; then
  echo "strecha.sh: --split names a split twice: '$split'" >&2; exit 2
fi
data="$root/../shared/data/strecha"
models="${SEMLOC_MODELS:-$root/target/models}"
bin="$root/target/release"
[ -x "$bin/localizer" ] || (cd "$root" && cargo build --release --workspace --quiet)
mkdir -p "$work"
peer_name="peer${peer_size:+_$peer_size}"
tag="$(echo "$features $mapper_args" | tr -c 'A-Za-z0-9,\n' '_')"
# What the map is built from and the queries are given: the survey's intrinsics (and the
# map's poses), or nothing (--uncalibrated).
if [ "$uncalibrated" = 1 ]; then
  tag="${tag}_uncalibrated"
  calibration=()
else
  calibration=(--intrinsics "$data/SCENE/intrinsics.txt")
fi
# calibration_of SCENE: the intrinsics arguments of one scene (the array calibration_args).
calibration_of() {
  calibration_args=("${calibration[@]/SCENE/$1}")
}
align_rows=()

echo "| scene, configuration | (0.05 m, 0.5 deg) % | (0.25 m, 2 deg) % | (0.5 m, 5 deg) % | median position error m | median rotation error deg | missing |"
echo "|---|---|---|---|---|---|---|"
# split_dir SCENE M:R: the folder of one scene and split.
split_dir() {
  if [ "$2" = "$protocol_split" ]; then echo "$work/$1"; else echo "$work/$1/split_${2%:*}_${2#*:}"; fi
}
# eval_row ROW GT RUNS...: one row of `localizer eval`, every query against GT.
eval_row() {
  local row="$1" gt="$2"
  shift 2
  "$bin/localizer" eval --poses "$@" --gt "$gt" --thresholds "0.05,0.5;0.25,2;0.5,5" --row "$row"
}
# pooled_row NAME KEY FILE: the row of NAME pooled over the splits of $scene; FILE is
# the poses file relative to each split's folder, SEED standing for the seed; the pooled
# files are $pooled/poses_KEY_sSEED.txt.
pooled_row() {
  local name="$1" key="$2" file="$3" seed sp parts runs=()
  for seed in $(seq 0 $((seeds - 1))); do
    parts=()
    for sp in "${splits[@]}"; do parts+=("$(split_dir "$scene" "$sp")/${file//SEED/$seed}"); done
    cat "${parts[@]}" > "$pooled/poses_${key}_s$seed.txt"
    runs+=("$pooled/poses_${key}_s$seed.txt")
  done
  eval_row "$scene, $name, pooled over $split" "$pooled/query_poses.txt" "${runs[@]}"
}
for scene in "${scenes[@]}"; do
  src="$data/$scene"
  [ -d "$src/images" ] || { echo "strecha.sh: no scene $src" >&2; exit 2; }
  peer_db=""
  for sp in "${splits[@]}"; do
    dir="$(split_dir "$scene" "$sp")"
    label="$scene"
    [ ${#splits[@]} = 1 ] || label="$scene, split $sp"
    split_images "$src/images" "$dir/db" "$dir/query" "${sp%:*}" "${sp#*:}" "$src/poses.txt" "$dir/query_poses.txt"
    calibration_of "$scene"
    if [ "$uncalibrated" = 1 ]; then
      # shellcheck disable=SC2086
      "$bin/mapper" build --images "$dir/db" --out "$dir/map_${tag}_sfm.db" --models "$models" ${features:+--features "$features"} \
        ${size:+--max-image-size "$size"} --cache "$work/network_outputs.sqlite" --quiet $mapper_args
      "$bin/mapper" align "$dir/map_${tag}_sfm.db" --poses "$src/poses.txt" --out "$dir/map_$tag.db" --json > "$dir/map_${tag}_align.json"
      align_rows+=("$("$root/.venv/bin/python" -c '
import json, statistics, sys
a = json.load(open(sys.argv[1]))
e = [r["residual"] for r in a["residuals"]]
print(f"| {sys.argv[2]} | {len(e)} | {statistics.median(e):.4f} | {max(e):.4f} |")' "$dir/map_${tag}_align.json" "$label")")
    else
      # shellcheck disable=SC2086
      "$bin/mapper" build --images "$dir/db" --out "$dir/map_$tag.db" --models "$models" ${features:+--features "$features"} \
        ${size:+--max-image-size "$size"} "${calibration_args[@]}" --poses "$src/poses.txt" \
        --cache "$work/network_outputs.sqlite" --quiet $mapper_args
    fi
    for cfg in $configs; do
      config_to_args "$cfg"
      runs=()
      for seed in $(seq 0 $((seeds - 1))); do
        out="$dir/poses_${tag}_${cfg}_s$seed.txt"
        "$bin/localizer" query --map "$dir/map_$tag.db" --images "$dir/query" --out "$out" \
          ${calibration_args[@]+"${calibration_args[@]}"} --models "$models" --report "${out%.txt}.json" \
          --cache "$work/network_outputs.sqlite" --set "seed=$seed" --quiet ${config_args[@]+"${config_args[@]}"} ${extra[@]+"${extra[@]}"}
        runs+=("$out")
      done
      eval_row "$label, $cfg" "$dir/query_poses.txt" "${runs[@]}"
      if [ "$timing" = 1 ]; then
        out="$dir/timing_${tag}_${cfg}.txt"
        "$bin/localizer" query --map "$dir/map_$tag.db" --images "$dir/query" --out "$out" \
          ${calibration_args[@]+"${calibration_args[@]}"} --models "$models" --report "${out%.txt}.json" \
          --quiet ${config_args[@]+"${config_args[@]}"} ${extra[@]+"${extra[@]}"}
      fi
    done
    if [ "$peer" = 1 ]; then
      runs=()
      for seed in $(seq 0 $((seeds - 1))); do
        # SIFT and its matching take no seed or split: the scene's first peer run
        # extracts, the others reuse its database and only verify again.
        source_args=(${peer_size:+--max-image-size "$peer_size"})
        [ -z "$peer_db" ] || source_args=(--reuse-database "$peer_db")
        "$root/.venv/bin/python" "$root/scripts/colmap_sift_peer.py" --scene "$src" --work "$dir/${peer_name}_s$seed" \
          --seed "$seed" --split "$sp" ${source_args[@]+"${source_args[@]}"} 2> "$dir/${peer_name}_s$seed.log"
        [ -n "$peer_db" ] || peer_db="$dir/${peer_name}_s$seed/database.db"
        runs+=("$dir/${peer_name}_s$seed/poses.txt")
      done
      eval_row "$label, COLMAP SIFT peer${peer_size:+ at $peer_size px}" "$dir/query_poses.txt" "${runs[@]}"
    fi
  done
  if [ ${#splits[@]} -gt 1 ]; then
    # Pooled rows: per seed, the poses of every split in one file, against every split's
    # ground truth in one file.
    pooled="$work/$scene/pooled"
    mkdir -p "$pooled"
    gts=()
    for sp in "${splits[@]}"; do gts+=("$(split_dir "$scene" "$sp")/query_poses.txt"); done
    cat "${gts[@]}" > "$pooled/query_poses.txt"
    for cfg in $configs; do pooled_row "$cfg" "${tag}_${cfg}" "poses_${tag}_${cfg}_sSEED.txt"; done
    if [ "$peer" = 1 ]; then pooled_row "COLMAP SIFT peer${peer_size:+ at $peer_size px}" "$peer_name" "${peer_name}_sSEED/poses.txt"; fi
  fi
done
if [ ${#align_rows[@]} -gt 0 ]; then
  echo
  echo "| map (SfM without intrinsics) | cameras fitted | median camera error after the similarity, m | largest, m |"
  echo "|---|---|---|---|"
  printf '%s\n' "${align_rows[@]}"
fi
if [ "$timing" = 1 ]; then
  echo
  echo "| configuration (no cache) | queries | median total s | median seconds per stage |"
  echo "|---|---|---|---|"
  for cfg in $configs; do
    reports=()
    for scene in "${scenes[@]}"; do
      for sp in "${splits[@]}"; do reports+=("$(split_dir "$scene" "$sp")/timing_${tag}_${cfg}.json"); done
    done
    row_extractors="$features"
    [ -n "$row_extractors" ] || row_extractors="the profile's extractors"
    "$bin/localizer" timings --reports "${reports[@]}" --row "$cfg ($row_extractors, ${size:-profile} px)"
  done
fi
