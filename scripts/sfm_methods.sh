#!/usr/bin/env bash
# The SfM methods of `mapper build --sfm` side by side on real photos with surveyed
# cameras (../shared/data/strecha): for each scene, a map of all its photos with their
# calibrated intrinsics and no poses, reconstructed by each method, then aligned to the
# survey with `mapper align --poses` on every camera. The alignment's residuals are each
# camera's error against the survey after the best similarity, in metres.
#
# Prints one Markdown row per scene and method: images registered, 3D points, mean
# reprojection error, COLMAP's seconds, and the camera error's median and largest value.
# The network outputs are cached in WORK_DIR, so that every method gets the same features
# and only the first one pays for the networks.
#
# With --synthetic N, the scene is instead the synthetic street rendered with N views
# (make-scene, seed 7; model-free `classic` features, pairs by retrieval), aligned to its
# true poses; errors are in the street's metres.
#
#   scripts/sfm_methods.sh [WORK_DIR] [--profile fast|accurate|int8] [--methods "incremental global hierarchical"]
#       [--scene NAME]... [--synthetic N]...
#   (defaults: ./sfm_methods, fast, all three methods, both strecha scenes)
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
work="${1:-$root/sfm_methods}"
shift || true
profile=fast
methods="incremental global hierarchical"
scenes=()
while [ $# -gt 0 ]; do
  case "$1" in
    --profile) profile="$2"; shift 2 ;;
    --methods) methods="$2"; shift 2 ;;
    --scene) scenes+=("$2"); shift 2 ;;
    --synthetic) scenes+=("synthetic_$2"); shift 2 ;;
    *) echo "sfm_methods.sh: unknown option $1" >&2; exit 2 ;;
  esac
done
[ ${#scenes[@]} -gt 0 ] || scenes=(fountain-P11 Herz-Jesus-P25)
models="${SEMLOC_MODELS:-$root/../shared/models-xfeat}"
bin="$root/target/release"
[ -x "$bin/mapper" ] || (cd "$root" && cargo build --release --workspace --quiet)
mkdir -p "$work"

echo "| scene | --sfm | registered | points | reprojection px | COLMAP s (audit s) | build s | registered again / dropped | camera error median m | largest m |"
echo "|---|---|---|---|---|---|---|---|---|---|"
for scene in "${scenes[@]}"; do
  if [[ "$scene" == synthetic_* ]]; then
    # The street at its true poses: images, intrinsics and poses as make-scene writes them.
    data="$work/$scene"
    [ -f "$data/intrinsics.txt" ] || "$bin/make-scene" --out "$data" --seed 7 --mapping "${scene#synthetic_}" --queries 1 --no-depth-preview > /dev/null
    images="$data/mapping"
    poses="$data/mapping_poses.txt"
    features=(--features classic)
  else
    data="$root/../shared/data/strecha/$scene"
    images="$data/images"
    poses="$data/poses.txt"
    features=(--profile "$profile")
  fi
  for method in $methods; do
    map="$work/${scene}_${features[1]}_$method.db"
    if ! "$bin/mapper" build --images "$images" --out "$map" --models "$models" "${features[@]}" --intrinsics "$data/intrinsics.txt" \
      --sfm "$method" --cache "$work/network_outputs.sqlite" --report "${map%.db}.json" --quiet 2> "${map%.db}.log"; then
      echo "| $scene | $method | failed: $(tail -n 1 "${map%.db}.log") | | | | | | | |"
      continue
    fi
    "$bin/mapper" align "$map" --poses "$poses" --out "${map%.db}_aligned.db" --json > "${map%.db}_aligned.json" 2> "${map%.db}_align.log"
    "$root/.venv/bin/python" - "${map%.db}.json" "${map%.db}_aligned.json" "$scene" "$method" <<'EOF'
import json, statistics, sys
build, aligned = (json.load(open(p)) for p in sys.argv[1:3])
errors = [r["residual"] for r in aligned["residuals"]]
audit = build.get("camera_audit") or {}
again = ", ".join("%s %.2f" % (c["name"], c["moved"]) for c in audit.get("reregistered", [])) or "0"
print("| %s | %s | %d/%d | %d | %.3f | %.1f (%.1f) | %.1f | %s / %s | %.4f | %.4f |" % (
    sys.argv[3], sys.argv[4], build["registered_images"], build["images"], build["points3d"],
    build["mean_reprojection_error_px"], build["stage_seconds"]["COLMAP"], audit.get("seconds", 0.0),
    build["total_seconds"], again, ", ".join(audit.get("dropped", [])) or "0", statistics.median(errors), max(errors)))
EOF
  done
done
