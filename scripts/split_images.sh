# Sourced by the scripts that split a folder of photos into map and query images
# (strecha.sh, profiles.sh, maps_that_last.sh, update_scaling.sh).
#
#   split_images SRC DB QUERY MOD REM [POSES QUERY_POSES]
#
# Links the images of folder SRC (absolute path; in name order, index from 0) whose
# index % MOD == REM into folder QUERY and the others into folder DB, both made afresh.
# With POSES, the query images' lines of that poses file are written to QUERY_POSES.
split_images() {
  local src="$1" db="$2" query="$3" mod="$4" rem="$5" poses="${6:-}" query_poses="${7:-}"
  rm -rf "$db" "$query"
  mkdir -p "$db" "$query"
  if [ -n "$query_poses" ]; then : > "$query_poses"; fi
  local i=0 img
  for img in $(ls "$src" | sort); do
    if [ $((i % mod)) = "$rem" ]; then
      ln -s "$src/$img" "$query/"
      if [ -n "$query_poses" ]; then grep "^$img " "$poses" >> "$query_poses"; fi
    else
      ln -s "$src/$img" "$db/"
    fi
    i=$((i + 1))
  done
}
