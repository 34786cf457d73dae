#!/usr/bin/env bash
# Stage times of a map built over Ray (scripts/ray_map.py) on 1 and on 2 worker nodes of
# one CPU each, beside one `mapper build` process of one thread and of every core, all on
# one strecha scene (its calibrated intrinsics, SfM from scratch). The Ray nodes are
# processes of this machine, each given one CPU: 2 nodes stand for 2 one-core machines.
# Every run starts from an empty cache; the configurations take turns, RUNS times.
#
# Prints a Markdown table: per configuration, the median (and range) over the runs of
# the describe stage (networks), the match stage, the final build (COLMAP and the rest,
# on the driver with every core) and the total; and whether every bundle has the same
# rows as the first single-process one (dates aside).
#
#   scripts/ray_bench.sh [WORK_DIR] [--scene Herz-Jesus-P25] [--profile fast] [--runs 5]
#       [--configs "single_1thread single_all ray_1node ray_2nodes"] (single_all is the reference)
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
work="${1:-$root/ray_bench}"
shift || true
scene=Herz-Jesus-P25
profile=fast
runs=5
configs="single_1thread single_all ray_1node ray_2nodes"
while [ $# -gt 0 ]; do
  case "$1" in
    --scene) scene="$2"; shift 2 ;;
    --profile) profile="$2"; shift 2 ;;
    --runs) runs="$2"; shift 2 ;;
    --configs) configs="$2"; shift 2 ;;
    *) echo "ray_bench.sh: unknown option $1" >&2; exit 2 ;;
  esac
done
bin="$root/target/release"
py="$root/.venv/bin/python"
[ -x "$bin/mapper" ] || (cd "$root" && cargo build --release --workspace --quiet)
data="$root/../shared/data/strecha/$scene"
models="${SEMLOC_MODELS:-$root/../shared/models-xfeat}"
options=(--models "$models" --profile "$profile" --intrinsics "$data/intrinsics.txt" --quiet)
mkdir -p "$work"
work="$(cd "$work" && pwd)"
export RAY_AUTH_TOKEN_PATH="$work/auth_token" RAY_USAGE_STATS_ENABLED=0
[ -s "$RAY_AUTH_TOKEN_PATH" ] || "$py" -c "import secrets; print(secrets.token_hex(32))" > "$RAY_AUTH_TOKEN_PATH"

nodes=()
# Each node's whole process group at once (`ray start --block` takes more than 20 s to act
# on SIGTERM), waited for.
stop_cluster() {
  for pid in "${nodes[@]}"; do kill -s KILL -- "-$pid" 2> /dev/null || true; done
  for pid in "${nodes[@]}"; do wait "$pid" 2> /dev/null || true; done
  nodes=()
}
trap stop_cluster EXIT
# A local cluster of N nodes of one CPU each (each node a process group of its own).
start_cluster() {
  local n="$1" port log
  port="$("$py" -c "import socket; s = socket.socket(); s.bind(('127.0.0.1', 0)); print(s.getsockname()[1])")"
  address="127.0.0.1:$port"
  for k in $(seq 0 $((n - 1))); do
    log="$work/ray_node_$k.log"
    if [ "$k" = 0 ]; then
      setsid "$root/.venv/bin/ray" start --block --head --port "$port" --include-dashboard=false --num-cpus 1 --disable-usage-stats --temp-dir "$work/ray" > "$log" 2>&1 &
    else
      setsid "$root/.venv/bin/ray" start --block --address "$address" --num-cpus 1 --disable-usage-stats --temp-dir "$work/ray" > "$log" 2>&1 &
    fi
    nodes+=($!)
    for _ in $(seq 600); do grep -q "Ray runtime started" "$log" && break; sleep 0.2; done
    grep -q "Ray runtime started" "$log" || { echo "ray_bench.sh: a Ray node did not start; see $log" >&2; exit 1; }
  done
}

results="$work/results.jsonl"
: > "$results"
for run in $(seq 1 "$runs"); do
  for config in $configs; do
    out="$work/$config.run$run"
    rm -rf "$out" && mkdir -p "$out"
    case "$config" in
      single_1thread)
        SEMLOC_ORT_THREADS=1 RAYON_NUM_THREADS=1 "$bin/mapper" build --images "$data/images" --out "$out/map.db" --cache "$out/cache.sqlite" --report "$out/build.json" "${options[@]}" ;;
      single_all)
        "$bin/mapper" build --images "$data/images" --out "$out/map.db" --cache "$out/cache.sqlite" --report "$out/build.json" "${options[@]}" ;;
      ray_*)
        n="${config#ray_}"; n="${n%nodes}"; n="${n%node}"
        start_cluster "$n"
        "$py" "$root/scripts/ray_map.py" --images "$data/images" --out "$out/map.db" --work "$out/work" --address "$address" --tasks "$n" --mapper "$bin/mapper" -- "${options[@]}" 2> "$out/driver.log"
        stop_cluster
        cp "$out/work/build.json" "$out/build.json" ;;
    esac
    "$py" - "$config" "$run" "$out" >> "$results" <<'EOF'
import json, sys
config, run, out = sys.argv[1], int(sys.argv[2]), sys.argv[3]
build = json.load(open(out + "/build.json"))
row = {"config": config, "run": run, "out": out, "registered": build["registered_images"], "images": build["images"]}
if config.startswith("ray"):
    report = json.load(open(out + "/work/report.json"))
    stages = report["stages"]
    row.update(describe=stages["describe"]["wall_seconds"], match=stages["match"]["wall_seconds"] + stages["merge features"]["wall_seconds"] + stages["merge matches"]["wall_seconds"],
               build=stages["build"]["wall_seconds"], total=report["total_seconds"])
else:
    s = build["stage_seconds"]
    row.update(describe=s["features"], match=s["matching"] + s["global descriptors"], build=build["total_seconds"] - s["features"] - s["matching"] - s["global descriptors"], total=build["total_seconds"])
row["colmap"] = build["stage_seconds"]["COLMAP"]
print(json.dumps(row))
EOF
  done
done

"$py" - "$results" "$scene" "$profile" <<'EOF'
import json, sqlite3, statistics, sys
rows = [json.loads(l) for l in open(sys.argv[1])]
def content(path, tables=None):
    db = sqlite3.connect(path)
    out = {}
    for (t,) in db.execute("SELECT name FROM sqlite_master WHERE type = 'table'"):
        if tables and t not in tables:
            continue
        r = db.execute(f"SELECT * FROM {t}").fetchall()
        if t == "metadata":
            r = [x for x in r if x[0] not in ("created_at", "lineage")]
        out[t] = sorted(map(repr, r))
    return out
def cache_of(r):
    return r["out"] + ("/work/network_outputs.sqlite" if r["config"].startswith("ray") else "/cache.sqlite")
outputs = ("features", "labels", "outputs", "matches")
for r in rows:
    ref = next(x for x in rows if x["run"] == r["run"] and x["config"] == "single_all")
    r["same_outputs"] = content(cache_of(r), outputs) == content(cache_of(ref), outputs)
    r["same_bundle"] = content(r["out"] + "/map.db") == content(ref["out"] + "/map.db")
print(f"{sys.argv[2]}, {sys.argv[3]} profile; medians over {max(r['run'] for r in rows)} runs (range):\n")
print("| configuration | describe s | pairs and matches s | build after (COLMAP) s | total s | registered | network outputs and matches as single_all's | bundle rows as single_all's |")
print("|---|---|---|---|---|---|---|---|")
fmt = lambda v: "%.1f (%.1f-%.1f)" % (statistics.median(v), min(v), max(v))
for config in dict.fromkeys(r["config"] for r in rows):
    rs = [r for r in rows if r["config"] == config]
    print(f"| {config} | {fmt([r['describe'] for r in rs])} | {fmt([r['match'] for r in rs])} | {fmt([r['build'] for r in rs])} ({fmt([r['colmap'] for r in rs])}) | {fmt([r['total'] for r in rs])} "
          f"| {rs[0]['registered']}/{rs[0]['images']} | {sum(r['same_outputs'] for r in rs)}/{len(rs)} same | {sum(r['same_bundle'] for r in rs)}/{len(rs)} same |")
EOF
