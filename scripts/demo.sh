#!/usr/bin/env bash
# The main job on a fresh machine, both tools: set up, generate the synthetic street scene,
# build its map (mapper, with whatever models are available; the built-in `classic`
# extractor if none), inspect it, localize its held-out queries (localizer), evaluate them
# against the scene's ground truth and write the pictures of every query.
#
#   scripts/demo.sh [WORK_DIR]      (default: ./demo)
#
# Models: SEMLOC_MODELS, else the project's models directory (target/models, which
# scripts/setup.sh writes from ../shared/models-aliked) when it exists.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
work="${1:-$root/demo}"
cd "$root"
scripts/setup.sh
bin="$root/target/release"

models="${SEMLOC_MODELS:-}"
if [ -z "$models" ] && [ -f "$root/target/models/models.toml" ]; then
  models="$root/target/models"
fi

echo "demo: generating the synthetic scene in $work/scene"
"$bin/make-scene" --out "$work/scene"

# At the surveyed poses of the mapping images, so that the map is in the ground truth's frame.
args=(build --images "$work/scene/mapping" --out "$work/scene_map.db" --intrinsics "$work/scene/intrinsics.txt" --poses "$work/scene/mapping_poses.txt")
query_args=()
if [ -n "$models" ]; then
  echo "demo: models from $models"
  args+=(--models "$models")
  query_args+=(--models "$models")
else
  echo "demo: no models directory; using the built-in classic extractor"
  args+=(--features classic)
fi
"$bin/mapper" "${args[@]}"
"$bin/mapper" inspect "$work/scene_map.db"

echo
echo "demo: localizing the $(ls "$work/scene/queries" | wc -l) held-out queries"
"$bin/localizer" query --map "$work/scene_map.db" --images "$work/scene/queries" --intrinsics "$work/scene/queries_intrinsics.txt" \
  ${query_args[@]+"${query_args[@]}"} --out "$work/query_poses.txt" --report "$work/query_report.json" --viz "$work/viz"
echo "demo: poses in $work/query_poses.txt, per-query report in $work/query_report.json"
echo "demo: pictures in $work/viz (<query>_scc.png: matches kept in cyan, removed by SCC in red; <query>_dcv.png: depth with DCV's verdicts)"
echo
echo "demo: the queries against the scene's ground truth (recall within metres, degrees)"
"$bin/localizer" eval --poses "$work/query_poses.txt" --gt "$work/scene/queries_poses.txt" --thresholds "0.05,0.5;0.25,2;0.5,5"
