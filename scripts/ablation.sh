#!/usr/bin/env bash
# Ablation of the query pipeline on the synthetic scene of data_samples (cars moved,
# lighting changed): the map is built with r2d2+disk and espnet at the scene's surveyed
# poses, then the queries are localized with the full pipeline and with each stage
# disabled alone (pydnet drives DCV). Prints a Markdown table. The queries' network
# outputs are cached (`localizer query --cache`), so only the first configuration runs the
# networks.
#
#   scripts/ablation.sh [WORK_DIR] [extra make-scene args]     (default WORK_DIR: ./ablation)
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
work="${1:-$root/ablation}"
shift || true
models="${SEMLOC_MODELS:-$root/../shared/models}"
bin="$root/target/release"
mkdir -p "$work"
[ -x "$bin/localizer" ] || (cd "$root" && cargo build --release --workspace --quiet)

"$bin/make-scene" --out "$work/scene" --no-depth-preview "$@" >&2
"$bin/mapper" build --images "$work/scene/mapping" --out "$work/map.db" --models "$models" \
  --features r2d2,disk --max-image-size 640 --intrinsics "$work/scene/intrinsics.txt" \
  --poses "$work/scene/mapping_poses.txt" --cache "$work/network_outputs.sqlite" --quiet

echo "| configuration | (0.25 m, 2 deg) % | (0.5 m, 5 deg) % | (5 m, 10 deg) % | median position error m | median rotation error deg | missing |"
echo "|---|---|---|---|---|---|---|"
for cfg in full scw scc multi cluster wransac dcv; do
  disable=(); label="full pipeline"
  if [ "$cfg" != full ]; then disable=(--disable "$cfg"); label="without $cfg"; fi
  "$bin/localizer" query --map "$work/map.db" --images "$work/scene/queries" --out "$work/poses_$cfg.txt" \
    --intrinsics "$work/scene/queries_intrinsics.txt" --models "$models" --report "$work/report_$cfg.json" \
    ${disable[@]+"${disable[@]}"} --cache "$work/network_outputs.sqlite" --quiet
  "$bin/localizer" eval --poses "$work/poses_$cfg.txt" --gt "$work/scene/queries_poses.txt" --row "$label"
done
