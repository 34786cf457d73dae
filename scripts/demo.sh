#!/usr/bin/env bash
# The main job on a fresh machine: set up, generate the synthetic street scene, build its
# map with whatever models are available (the built-in `classic` extractor if none),
# and print the bundle's statistics.
#
#   scripts/demo.sh [WORK_DIR]      (default: ./demo)
#
# Models: SEMLOC_MODELS, else ../shared/models beside the checkout when it exists.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
work="${1:-$root/demo}"
cd "$root"
scripts/setup.sh
bin="$root/target/release"

models="${SEMLOC_MODELS:-}"
if [ -z "$models" ] && [ -f "$root/../shared/models/models.toml" ]; then
  models="$(cd "$root/../shared/models" && pwd)"
fi

echo "demo: generating the synthetic scene in $work/scene"
"$bin/make-scene" --out "$work/scene"

args=(build --images "$work/scene/mapping" --out "$work/scene_map.db" --intrinsics "$work/scene/intrinsics.txt")
if [ -n "$models" ]; then
  echo "demo: models from $models"
  args+=(--models "$models" --features r2d2,disk --max-image-size 640)
else
  echo "demo: no models directory; using the built-in classic extractor"
  args+=(--features classic)
fi
"$bin/mapper" "${args[@]}"
"$bin/mapper" inspect "$work/scene_map.db"
