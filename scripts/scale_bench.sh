#!/usr/bin/env bash
# How opening and querying a map grow with the map (issue 23): maps of about 100, 1,000
# and 10,000 images, each made of copies of one real map laid side by side
# (`scale-bench tile`: real rows, ids, poses and points moved per copy, each copy's
# global descriptors keyed so that copies are unrelated, as other streets would be; a
# synthetic district of real-sized rows, not a real district). For each size: file size,
# time to open and resident memory after opening (`scale-bench open`, 5 runs in fresh
# processes, medians), then 100 queries through `localizer query` (median time per query
# with the networks' outputs cached, so that the map's share is not hidden behind them;
# the process's peak resident memory; whether the poses equal the smallest map's). Then
# what brute-force retrieval over 100,000 images costs. Writes WORK/scale.json for
# `bench-report` and prints a Markdown table.
#
# The real map is the strecha Herz-Jesus-P25 map of the fast profile at its surveyed
# poses (3:1 split, as scripts/strecha.sh); the queries are that scene's 25 photos, in
# turn, under 100 names, with their calibrated intrinsics.
#
# Usage: scripts/scale_bench.sh WORK [--sizes "100 1000 10000"] [--queries 100]
#        [--retrieval-images 100000] [--map SRC.db --photos DIR [--intrinsics FILE]]
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
# shellcheck source=split_images.sh
source "$root/scripts/split_images.sh"
work="${1:?usage: scale_bench.sh WORK [--sizes ...] [--queries N] [--retrieval-images N] [--map SRC.db --photos DIR]}"
shift
sizes="100 1000 10000"
queries=100
retrieval_images=100000
src=""
photos=""
intrinsics=""
while [ $# -gt 0 ]; do
  case "$1" in
    --sizes) sizes="$2"; shift 2 ;;
    --queries) queries="$2"; shift 2 ;;
    --retrieval-images) retrieval_images="$2"; shift 2 ;;
    --map) src="$2"; shift 2 ;;
    --photos) photos="$2"; shift 2 ;;
    --intrinsics) intrinsics="$2"; shift 2 ;;
    *) echo "scale_bench.sh: unknown option $1" >&2; exit 2 ;;
  esac
done
models="${SEMLOC_MODELS:-$root/../shared/models-xfeat}"
bin="$root/target/release"
[ -x "$bin/scale-bench" ] || (cd "$root" && cargo build --release --workspace --quiet)
mkdir -p "$work"
scene="$root/../shared/data/strecha/Herz-Jesus-P25"
if [ -z "$src" ]; then
  split_images "$scene/images" "$work/db" "$work/query" 3 1 "$scene/poses.txt" "$work/query_poses.txt"
  src="$work/source.db"
  [ -f "$src" ] || "$bin/mapper" build --images "$work/db" --out "$src" --models "$models" --profile fast \
    --intrinsics "$scene/intrinsics.txt" --poses "$scene/poses.txt" --cache "$work/network_outputs.sqlite" --quiet
  photos="$scene/images"
  intrinsics="$scene/intrinsics.txt"
fi
[ -n "$photos" ] || { echo "scale_bench.sh: --map needs --photos" >&2; exit 2; }

# The queries: the photos in turn, under distinct names, each with its camera.
rm -rf "$work/queries"
mkdir -p "$work/queries"
: > "$work/queries_intrinsics.txt"
mapfile -t all < <(ls "$photos" | sort)
for ((i = 0; i < queries; i++)); do
  p="${all[$((i % ${#all[@]}))]}"
  name="$(printf 'q%03d' "$i")_$p"
  ln -s "$(cd "$photos" && pwd)/$p" "$work/queries/$name"
  if [ -n "$intrinsics" ]; then grep "^$p " "$intrinsics" | sed "s/^$p /$name /" >> "$work/queries_intrinsics.txt"; fi
done

median() { sort -g | awk '{v[NR] = $1} END {print v[int((NR + 1) / 2)]}'; }
query_map() { # map out_prefix
  /usr/bin/time -f "%M" -o "$2.rss" "$bin/localizer" query --map "$1" --images "$work/queries" --out "$2.txt" --report "$2.json" \
    --models "$models" --profile fast --cache "$work/network_outputs.sqlite" --quiet ${intrinsics:+--intrinsics "$work/queries_intrinsics.txt"}
}

# The networks' outputs of every photo, computed once.
query_map "$src" "$work/warm"
echo "| images | file | open (median of 5) | resident memory after open | median query time ($queries queries, networks cached) | peak resident memory over the queries | poses equal to the smallest map's |"
echo "|---|---|---|---|---|---|---|"
rows=()
first=""
for size in $sizes; do
  map="$work/map_$size.db"
  [ -f "$map" ] || "$bin/scale-bench" tile --map "$src" --images "$size" --out "$map" 2>/dev/null
  opens=()
  for _ in 1 2 3 4 5; do opens+=("$("$bin/scale-bench" open --map "$map")"); done
  open_s=$(printf '%s\n' "${opens[@]}" | sed 's/.*"open_s":\([0-9.e-]*\).*/\1/' | median)
  rss=$(printf '%s\n' "${opens[@]}" | sed 's/.*"rss_mib_after_open":\([0-9.e-]*\).*/\1/' | median)
  images=$(printf '%s\n' "${opens[0]}" | sed 's/.*"images":\([0-9]*\).*/\1/')
  bytes=$(printf '%s\n' "${opens[0]}" | sed 's/.*"file_bytes":\([0-9]*\).*/\1/')
  query_map "$map" "$work/query_$size"
  query_s=$(grep -o '"total": [0-9.]*' "$work/query_$size.json" | awk '{print $2 / 1000}' | median)
  peak=$(awk '{print $1 / 1024}' "$work/query_$size.rss")
  [ -n "$first" ] || first="$work/query_$size.txt"
  same=$(cmp -s "$first" "$work/query_$size.txt" && echo yes || echo no)
  printf '| %s | %.1f MB | %.3f s | %.0f MiB | %.3f s | %.0f MiB | %s |\n' "$images" "$(awk "BEGIN {print $bytes / 1e6}")" "$open_s" "$rss" "$query_s" "$peak" "$same"
  rows+=("{\"images\": $images, \"file_bytes\": $bytes, \"open_s\": $open_s, \"rss_mib_after_open\": $rss, \"median_query_s\": $query_s, \"peak_rss_mib_queries\": $peak, \"poses_equal_smallest\": \"$same\"}")
done
dim=$("$bin/scale-bench" open --map "$src" | sed 's/.*"global_descriptor_dim":\([0-9]*\).*/\1/')
retrieval=$("$bin/scale-bench" retrieval --images "$retrieval_images" --dim "$dim")
echo
echo "Brute-force retrieval over $retrieval_images images: $retrieval"
{
  echo "{\"maps\": ["
  (IFS=,; echo "${rows[*]}")
  echo "], \"retrieval\": $retrieval, \"source\": \"$src\", \"queries\": $queries}"
} > "$work/scale.json"
