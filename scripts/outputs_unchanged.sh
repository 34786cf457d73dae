#!/usr/bin/env bash
# Whether a change to the code changed what the tools write: the binaries of before and
# after on the same inputs, with the standard profile. The synthetic street (seed 11, 10
# views at their true poses) and fountain-P11 (at the survey's poses) are mapped by each,
# the bundles compared table by table (scripts/compare_bundles.py, the dates of writing
# aside), and the queries (the street's 4, three fountain-P11 photos) localized by each
# against the new map at seeds 0, 1 and 2, their poses files compared byte by byte.
#
#   scripts/outputs_unchanged.sh OLD_BIN_DIR NEW_BIN_DIR WORK_DIR
#
# OLD_BIN_DIR and NEW_BIN_DIR hold `mapper`, `localizer` and `make-scene` (a target/release
# of each tree). Models: SEMLOC_MODELS, else target/models. Exit 1 on any difference.
set -euo pipefail
if [ $# -ne 3 ]; then
  sed -n '2,12p' "$0" >&2
  exit 2
fi
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
old="$(cd "$1" && pwd)"; new="$(cd "$2" && pwd)"; work="$3"
models="${SEMLOC_MODELS:-$root/target/models}"
shared="${SEMLOC_SHARED_DIR:-$root/../shared}"
fountain="$shared/data/strecha/fountain-P11"
for b in "$old" "$new"; do
  for tool in mapper localizer make-scene; do
    [ -x "$b/$tool" ] || { echo "outputs_unchanged: $b/$tool is missing (build that tree with cargo build --release)" >&2; exit 2; }
  done
done
mkdir -p "$work" && cd "$work"
"$new/make-scene" --out scene --seed 11 --mapping 10 --queries 4 --no-depth-preview > /dev/null
mkdir -p fountain_queries && cp "$fountain/images/0000.jpg" "$fountain/images/0005.jpg" "$fountain/images/0010.jpg" fountain_queries/
different=0
for v in old new; do
  bin="$old"; [ $v = new ] && bin="$new"
  "$bin/mapper" build --images scene/mapping --out "street_$v.db" --models "$models" --intrinsics scene/intrinsics.txt --poses scene/mapping_poses.txt --cache "cache_$v.sqlite" --quiet
  "$bin/mapper" build --images "$fountain/images" --out "fountain_$v.db" --models "$models" --intrinsics "$fountain/intrinsics.txt" --poses "$fountain/poses.txt" --cache "cache_$v.sqlite" --quiet
done
for m in street fountain; do
  echo "bundle $m:"
  python3 "$root/scripts/compare_bundles.py" "${m}_old.db" "${m}_new.db" || different=1
done
for seed in 0 1 2; do
  for v in old new; do
    bin="$old"; [ $v = new ] && bin="$new"
    "$bin/localizer" query --map street_new.db --images scene/queries --intrinsics scene/queries_intrinsics.txt --models "$models" --out "street_${v}_$seed.txt" --set "seed=$seed" --quiet
    "$bin/localizer" query --map fountain_new.db --images fountain_queries --intrinsics "$fountain/intrinsics.txt" --models "$models" --out "fountain_${v}_$seed.txt" --set "seed=$seed" --quiet
  done
  for m in street fountain; do
    if cmp -s "${m}_old_$seed.txt" "${m}_new_$seed.txt"; then
      echo "$m queries, seed $seed: poses identical ($(wc -l < "${m}_new_$seed.txt") poses)"
    else
      echo "$m queries, seed $seed: poses DIFFER"; different=1
    fi
  done
done
exit $different
