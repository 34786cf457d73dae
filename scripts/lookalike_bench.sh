#!/usr/bin/env bash
# Retrieval among look-alike streets (issue 41, part 2): N synthetic streets (make-scene,
# seeds FIRST..FIRST+N-1, the same texture library, so every street is built of the same
# kinds of facades) laid side by side as parallel streets of one district (`--origin
# 0,k*SPACING`: each street's block closes its own view, as a city block does), mapped
# together at their true poses into one map. For each of the first TARGETS streets, its
# queries are localized against the district's map and against the street's own map
# (its views alone, the same poses), and again against the district placed on the Earth
# (`mapper align --geodetic-origin`: the district's metres as east-north-up at a point
# in Paris) with each query photo carrying a GPS fix in its EXIF (`scripts/geotag.py`):
# its true camera centre moved by a seeded Gaussian error of SIGMA metres per axis, with
# SIGMA as the fix's reported accuracy, for each SIGMA of GPS_SIGMAS. The localizer turns
# the fix into a horizontal prior of radius max(gps_prior_radius, 3 SIGMA).
#
# Per map and target street: pose recall within (0.05 m, 0.5 deg), median position
# error, median query time with the networks' outputs cached (every map sees the same
# network outputs; their time is the same for each map and printed once), retrieval
# recall at 1/5/10 (the queries with an image of their own street among the first k
# retrieved) and what became of the other streets' candidates among the top k: rejected
# by SCW, by pose clustering, for want of 3D matches, or kept into the pose. Prints a
# Markdown table (median over the target streets with their range) and writes
# WORK/lookalike.json.
#
# Usage: scripts/lookalike_bench.sh WORK [--streets 10] [--views 100] [--queries 8]
#        [--targets 3] [--first-seed 101] [--spacing 70] [--size 320x240]
#        [--features classic] [--gps-sigmas "5 15"] [--prior-radius M (gps_prior_radius; default the localizer's)]
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
usage="usage: lookalike_bench.sh WORK [--streets N] [--views N] [--queries N] [--targets N] [--first-seed S] [--spacing M] [--size WxH] [--features F] [--gps-sigmas \"M ...\"] [--prior-radius M]"
work="${1:?$usage}"
shift
streets=10
views=100
queries=8
targets=3
first=101
spacing=70
size=320x240
features=classic
gps_sigmas="5 15"
prior_radius=""
origin="48.8867,2.3431,130"
while [ $# -gt 0 ]; do
  case "$1" in
    --streets) streets="$2"; shift 2 ;;
    --views) views="$2"; shift 2 ;;
    --queries) queries="$2"; shift 2 ;;
    --targets) targets="$2"; shift 2 ;;
    --first-seed) first="$2"; shift 2 ;;
    --spacing) spacing="$2"; shift 2 ;;
    --size) size="$2"; shift 2 ;;
    --features) features="$2"; shift 2 ;;
    --gps-sigmas) gps_sigmas="$2"; shift 2 ;;
    --prior-radius) prior_radius="$2"; shift 2 ;;
    *) echo "lookalike_bench.sh: unknown option $1" >&2; echo "$usage" >&2; exit 2 ;;
  esac
done
[ "$targets" -le "$streets" ] || { echo "lookalike_bench.sh: --targets $targets is more than --streets $streets" >&2; exit 2; }
width="${size%x*}"
height="${size#*x}"
models="${SEMLOC_MODELS:-$root/../shared/models}"
bin="$root/target/release"
[ -x "$bin/make-scene" ] || (cd "$root" && cargo build --release --workspace --quiet)
python="$root/.venv/bin/python"
[ -x "$python" ] || python=python3
mkdir -p "$work"
cache="$work/network_outputs.sqlite"
build_map() { # images intrinsics poses out
  [ -f "$4" ] && return 0
  local started=$SECONDS
  "$bin/mapper" build --images "$1" --out "$4" --models "$models" --features "$features" --intrinsics "$2" --poses "$3" \
    --cache "$cache" --report "${4%.db}.build.json" --quiet
  echo $((SECONDS - started)) > "${4%.db}.seconds"
}

# The streets, each in its own place in the district.
district="$work/district_$streets"
mkdir -p "$district/images"
: > "$district/intrinsics.txt"
: > "$district/poses.txt"
for ((k = 0; k < streets; k++)); do
  seed=$((first + k))
  street="$work/streets/s$seed"
  [ -f "$street/scene.json" ] || "$bin/make-scene" --out "$street" --seed "$seed" --width "$width" --height "$height" \
    --mapping "$views" --queries "$queries" --origin "0,$((k * spacing))" --no-depth-preview > /dev/null
  for f in "$street"/mapping/*.png; do ln -sf "$f" "$district/images/s${seed}_$(basename "$f")"; done
  sed "s/^/s${seed}_/" "$street/intrinsics.txt" >> "$district/intrinsics.txt"
  sed "s/^/s${seed}_/" "$street/mapping_poses.txt" >> "$district/poses.txt"
done
build_map "$district/images" "$district/intrinsics.txt" "$district/poses.txt" "$district/map.db"
# The district on the Earth: its poses are already in its metres, so the similarity is
# the identity and only the frame is declared.
[ -f "$district/map_geo.db" ] || "$bin/mapper" align "$district/map.db" --poses "$district/poses.txt" --geodetic-origin "$origin" \
  --out "$district/map_geo.db" > "$district/align.txt"

query() { # map out_prefix images... (the rest: extra localizer options after --)
  local map="$1" out="$2"
  shift 2
  "$bin/localizer" query --map "$map" --out "$out.txt" --report "$out.json" --models "$models" --features "$features" \
    --cache "$cache" --quiet "$@"
}

for ((k = 0; k < targets; k++)); do
  seed=$((first + k))
  street="$work/streets/s$seed"
  out="$work/target_s$seed"
  mkdir -p "$out"
  build_map "$street/mapping" "$street/intrinsics.txt" "$street/mapping_poses.txt" "$out/own.db"
  intrinsics=(--intrinsics "$street/queries_intrinsics.txt")
  # The first pass fills the cache and gives the networks' own time.
  [ -f "$out/networks.json" ] || query "$out/own.db" "$out/networks" --images "$street/queries" "${intrinsics[@]}"
  query "$out/own.db" "$out/own" --images "$street/queries" "${intrinsics[@]}"
  query "$district/map.db" "$out/district" --images "$street/queries" "${intrinsics[@]}"
  # A phone's fix in each photo's EXIF, for each error: the true centre moved by a seeded
  # Gaussian error, the error written as the fix's accuracy.
  for sigma in $gps_sigmas; do
    "$python" - "$street/queries_poses.txt" "$sigma" "$seed" > "$out/fixes_s$sigma.txt" <<'EOF'
import random, sys
poses, sigma, seed = sys.argv[1], float(sys.argv[2]), int(sys.argv[3])
rng = random.Random(seed * 1000 + round(sigma * 10))
for line in open(poses):
    f = line.split()
    if len(f) != 8:
        continue
    qw, qx, qy, qz, tx, ty, tz = map(float, f[1:])
    # The camera centre -R^T t, R from the unit quaternion (world-to-camera).
    r = [[1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)],
         [2 * (qx * qy + qz * qw), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw)],
         [2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx * qx + qy * qy)]]
    c = [-sum(r[i][j] * (tx, ty, tz)[i] for i in range(3)) for j in range(3)]
    print("%s %.3f %.3f %.1f" % (f[0], c[0] + rng.gauss(0, sigma), c[1] + rng.gauss(0, sigma), sigma))
EOF
    "$python" "$root/scripts/geotag.py" "$street/queries" "$out/gps_s$sigma" --fixes "$out/fixes_s$sigma.txt" --origin "$origin" > /dev/null
    # The geotagged files are new to the cache: a first pass fills it, as for the others.
    [ -f "$out/gps_s${sigma}_networks.json" ] || query "$district/map_geo.db" "$out/gps_s${sigma}_networks" --images "$out/gps_s$sigma" "${intrinsics[@]}"
    query "$district/map_geo.db" "$out/gps_s$sigma" --images "$out/gps_s$sigma" "${intrinsics[@]}" ${prior_radius:+--set "gps_prior_radius=$prior_radius"}
  done
  for run in own district $(for sigma in $gps_sigmas; do echo "gps_s$sigma"; done); do
    "$bin/localizer" eval --poses "$out/$run.txt" --gt "$street/queries_poses.txt" --thresholds "0.05,0.5;0.25,2" --json > "$out/$run.eval.json"
  done
done

"$python" - "$work" "$streets" "$views" "$targets" "$first" "$district/map.db" $gps_sigmas <<'EOF'
import json, os, statistics, sys
work, streets, views, targets, first = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
district, sigmas = sys.argv[6], sys.argv[7:]

def street_of(image):
    return image.split("_", 1)[0] if image.startswith("s") and "_" in image else None

def figures(target, run):
    out = os.path.join(work, "target_s%d" % target)
    report = json.load(open(os.path.join(out, run + ".json")))
    ev = json.load(open(os.path.join(out, run + ".eval.json")))
    own = "s%d" % target
    # The own map's images carry no street prefix: all of them are the right street's.
    right = lambda image: street_of(image) in (None, own)
    n = len(report)
    recall = {k: sum(any(right(c["image"]) for c in q["candidates"][:k]) for q in report) / n for k in (1, 5, 10)}
    wrong = {"retrieved": 0, "scw": 0, "cluster": 0, "no 3D matches": 0, "kept": 0}
    for q in report:
        for c in q["candidates"]:
            if right(c["image"]):
                continue
            wrong["retrieved"] += 1
            wrong[c["rejected_by"] or "kept"] = wrong.get(c["rejected_by"] or "kept", 0) + 1
    totals = [q["timings_ms"]["total"] for q in report if "total" in q.get("timings_ms", {})]
    within = ev["recall"][0]["fraction"]
    return {
        "queries": n,
        "pose_recall_5cm_05deg": within,
        "median_position_error_m": ev["median_position_error_m"],
        "median_query_ms": statistics.median(totals),
        "retrieval_recall": recall,
        "other_streets_candidates": wrong,
        "prior_images_within": [q["prior"]["images_within"] for q in report if q.get("prior")],
        "prior_radius_m": [float(q["prior"]["near"].split(",")[-1]) for q in report if q.get("prior")],
    }

runs = ["own", "district"] + ["gps_s" + s for s in sigmas]
rows = {run: [figures(first + k, run) for k in range(targets)] for run in runs}
networks = [statistics.median(q["timings_ms"]["networks"] for q in json.load(open(os.path.join(work, "target_s%d" % (first + k), "networks.json")))) for k in range(targets)]
seconds = lambda db: float(open(db[:-3] + ".seconds").read()) if os.path.exists(db[:-3] + ".seconds") else None

def spread(values, fmt):
    values = [v for v in values if v is not None]
    if not values:
        return "-"
    m = statistics.median(values)
    return (fmt % m) + ("" if min(values) == max(values) else " [" + fmt % min(values) + "-" + fmt % max(values) + "]")

label = {"own": "the street's own map (%d views)" % views, "district": "district (%d streets, %d views)" % (streets, streets * views)}
for s in sigmas:
    radii = [r for k in rows["gps_s" + s] for r in k["prior_radius_m"]]
    within = [n for k in rows["gps_s" + s] for n in k["prior_images_within"]]
    label["gps_s" + s] = "district + EXIF GPS (error %s m per axis; R %s m, %s images within)" % (s, spread(radii, "%.0f"), spread(within, "%.0f"))
print("| map | pose recall (5 cm, 0.5 deg) | median error m | median query ms (networks cached) | retrieval recall @1 / @5 / @10 | other streets' candidates: retrieved / SCW / cluster / no 3D / kept |")
print("|---|---|---|---|---|---|")
for run, rs in rows.items():
    w = lambda key: sum(r["other_streets_candidates"].get(key, 0) for r in rs)
    print("| %s | %s | %s | %s | %s / %s / %s | %d / %d / %d / %d / %d |" % (
        label[run], spread([r["pose_recall_5cm_05deg"] for r in rs], "%.3f"), spread([r["median_position_error_m"] for r in rs], "%.4f"),
        spread([r["median_query_ms"] for r in rs], "%.0f"), *(spread([r["retrieval_recall"][k] for r in rs], "%.2f") for k in (1, 5, 10)),
        w("retrieved"), w("scw"), w("cluster"), w("no 3D matches"), w("kept")))
print()
print("Targets s%d-s%d, %d queries each; networks' own time per query %s ms; district map built in %s s." % (
    first, first + targets - 1, rows["own"][0]["queries"], spread(networks, "%.0f"), spread([seconds(district)], "%.0f")))
json.dump({"streets": streets, "views_per_street": views, "targets": targets, "first_seed": first, "gps_sigmas_m": sigmas,
           "runs": rows, "networks_ms": networks, "district_build_s": seconds(district)},
          open(os.path.join(work, "lookalike.json"), "w"), indent=1)
EOF
