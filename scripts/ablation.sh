#!/usr/bin/env bash
# Ablation of the query pipeline on the synthetic scene of data_samples (cars moved,
# lighting changed): the map is built with the profile's extractors (or --features) and
# espnet at the scene's surveyed poses, then the queries are localized with the full pipeline and with each stage
# disabled alone (pydnet drives DCV). With --seeds N each configuration runs with RANSAC
# seeds 0..N-1 and every figure is the median over the seeds with its range. Prints a
# Markdown table. The queries' network outputs are cached (`localizer query --cache`), so
# only the first configuration runs the networks.
#
# The map is described at the profile's size (--mapper-args "--profile fast"; standard:
# ALIKED at 1024 px, the scene's 640x480 images enlarged; accurate: up to 1024 px, which
# leaves them as they are; fast: XFeat at 1280 px, enlarged) unless --max-image-size says
# otherwise.
#
#   scripts/ablation.sh [WORK_DIR] [--seeds N] [--features a,b] [--mapper-args "..."]
#       [--configs "full scw ... plain"] [--max-image-size N] [--localizer-args "..."] [-- extra make-scene args]
#   (configuration names: scripts/configs.sh)
#   (default WORK_DIR: ./ablation, 1 seed, the profile's extractors (default: standard), every
#   configuration; models: target/models, SEMLOC_MODELS overrides)
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
# shellcheck source=configs.sh
source "$root/scripts/configs.sh"
work="${1:-$root/ablation}"
shift || true
seeds=1
features=""
mapper_args=""
configs="full scw scc multi cluster wransac dcv"
size=""
localizer_args=""
scene_args=()
while [ $# -gt 0 ]; do
  case "$1" in
    --seeds) seeds="$2"; shift 2 ;;
    --features) features="$2"; shift 2 ;;
    --mapper-args) mapper_args="$2"; shift 2 ;;
    --configs) configs="$2"; shift 2 ;;
    --max-image-size) size="$2"; shift 2 ;;
    --localizer-args) localizer_args="$2"; shift 2 ;;
    --) shift; scene_args=("$@"); break ;;
    *) scene_args+=("$1"); shift ;;
  esac
done
models="${SEMLOC_MODELS:-$root/target/models}"
bin="$root/target/release"
mkdir -p "$work"
[ -x "$bin/localizer" ] || (cd "$root" && cargo build --release --workspace --quiet)

"$bin/make-scene" --out "$work/scene" --no-depth-preview ${scene_args[@]+"${scene_args[@]}"} >&2
tag="$(echo "$features $mapper_args" | tr -c 'A-Za-z0-9,\n' '_')"
map="$work/map_$tag.db"
# shellcheck disable=SC2086
"$bin/mapper" build --images "$work/scene/mapping" --out "$map" --models "$models" \
  ${features:+--features "$features"} ${size:+--max-image-size "$size"} --intrinsics "$work/scene/intrinsics.txt" \
  --poses "$work/scene/mapping_poses.txt" --cache "$work/network_outputs.sqlite" --quiet $mapper_args

echo "| configuration | (0.05 m, 0.5 deg) % | (0.25 m, 2 deg) % | (0.5 m, 5 deg) % | median position error m | median rotation error deg | missing |"
echo "|---|---|---|---|---|---|---|"
for cfg in $configs; do
  config_to_args "$cfg"
  label="$cfg"
  case "$cfg" in full) label="full pipeline" ;; scw|scc|multi|cluster|wransac|dcv) label="without $cfg" ;; esac
  runs=()
  for seed in $(seq 0 $((seeds - 1))); do
    suffix="${tag}_${cfg}_s$seed"
    "$bin/localizer" query --map "$map" --images "$work/scene/queries" --out "$work/poses_$suffix.txt" \
      --intrinsics "$work/scene/queries_intrinsics.txt" --models "$models" --report "$work/report_$suffix.json" \
      ${config_args[@]+"${config_args[@]}"} --set "seed=$seed" --cache "$work/network_outputs.sqlite" --quiet $localizer_args
    runs+=("$work/poses_$suffix.txt")
  done
  "$bin/localizer" eval --poses "${runs[@]}" --gt "$work/scene/queries_poses.txt" --thresholds "0.05,0.5;0.25,2;0.5,5" --row="$label"
done
