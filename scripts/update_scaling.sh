#!/usr/bin/env bash
# What an update costs beside a full rebuild: the synthetic street with 210 views
# (make-scene, seed 7), an SfM map of 200 of them (every view but the 10 at 10, 31, 52,
# ... 199), updated with those 10 (`mapper update`), and the full rebuild of all 210;
# model-free `classic` features, the scene's intrinsics used as given, pairs by
# retrieval (auto: top 20). The update and the rebuild find every feature in the cache
# (as a rebuild after a scene change would), so their times are matching and COLMAP.
# Prints the stage times of the three runs and the update's share of the full rebuild.
#
#   scripts/update_scaling.sh [WORK_DIR]   (default ./update_scaling)
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
# shellcheck source=split_images.sh
source "$root/scripts/split_images.sh"
work="$(mkdir -p "${1:-$root/update_scaling}" && cd "${1:-$root/update_scaling}" && pwd)"
bin="$root/target/release"
[ -x "$bin/mapper" ] || { echo "update_scaling: build first (scripts/setup.sh)" >&2; exit 1; }
cd "$work"

[ -f scene/intrinsics.txt ] || "$bin/make-scene" --out scene --seed 7 --mapping 210 --queries 8 --no-depth-preview
split_images "$work/scene/mapping" old200 new10 21 10
rm -rf all210 && mkdir -p all210
for f in "$work"/scene/mapping/*.png; do ln -s "$f" all210/; done
build() { "$bin/mapper" build --images "$1" --features classic --intrinsics scene/intrinsics.txt --out "$2" --report "$2.json" --quiet; }
seconds() { grep -o "\"$2\": [0-9.]*" "$1" | head -n1 | awk '{printf "%.1f", $2}'; }

build old200 old200.db
# The new views' features into the cache too (their own SfM may fail: spread along the
# street, they need not overlap), so that neither the update nor the rebuild computes any.
build new10 warm.db 2>/dev/null || true
"$bin/mapper" update old200.db --add new10 --intrinsics scene/intrinsics.txt --out updated.db --report updated.json --quiet
build all210 all210.db

echo "| run | images | features | matching | COLMAP | total (s) |"
echo "|---|---|---|---|---|---|"
echo "| build of the 200 | 200 | $(seconds old200.db.json features) | $(seconds old200.db.json matching) | $(seconds old200.db.json COLMAP) | $(seconds old200.db.json total_seconds) |"
echo "| update with 10 | 210 | $(seconds updated.json features) | $(seconds updated.json matching) | $(seconds updated.json COLMAP) | $(seconds updated.json total_seconds) |"
echo "| full rebuild of the 210 | 210 | $(seconds all210.db.json features) | $(seconds all210.db.json matching) | $(seconds all210.db.json COLMAP) | $(seconds all210.db.json total_seconds) |"
awk -v u="$(seconds updated.json total_seconds)" -v f="$(seconds all210.db.json total_seconds)" 'BEGIN { printf "update / full rebuild: %.1f %%\n", 100 * u / f }'
grep -o '"images_not_registered": \[[^]]*\]' updated.json || true
