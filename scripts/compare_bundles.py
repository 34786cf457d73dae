#!/usr/bin/env python3
"""Compares two map bundles table by table, row by row: a change to the code that should
not change what the mapper writes (a refactor) is checked by building one map with the
binaries before and after it. The time of writing (metadata's created_at and each lineage
entry's date) is all that may differ.

    python3 scripts/compare_bundles.py OLD.db NEW.db

Prints the tables that differ and how many of their rows; exit status 1 when any does."""
import json
import sqlite3
import sys


def undated(rows):
    """metadata's rows, less the dates of writing."""
    out = []
    for key, value in rows:
        if key == "lineage":
            value = json.dumps([{f: v for f, v in entry.items() if f != "date"} for entry in json.loads(value)])
        out.append((key, value))
    return out


def main():
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    try:
        a, b = (sqlite3.connect(f"file:{p}?mode=ro", uri=True) for p in sys.argv[1:3])
        tables = lambda c: sorted(r[0] for r in c.execute("SELECT name FROM sqlite_master WHERE type='table'"))
        ta, tb = tables(a), tables(b)
    except sqlite3.Error as e:
        sys.exit(f"compare_bundles: cannot read {sys.argv[1]} or {sys.argv[2]} as SQLite bundles: {e}")
    if ta != tb:
        print(f"the tables differ: {ta} against {tb}")
        sys.exit(1)
    differing = 0
    for t in ta:
        if t == "metadata":
            q = "SELECT key, value FROM metadata WHERE key != 'created_at' ORDER BY key"
            ra, rb = undated(a.execute(q)), undated(b.execute(q))
        else:
            q = f"SELECT * FROM {t} ORDER BY 1"
            ra, rb = list(a.execute(q)), list(b.execute(q))
        if ra != rb:
            differing += 1
            rows = sum(x != y for x, y in zip(ra, rb)) + abs(len(ra) - len(rb))
            print(f"{t}: {rows} of {max(len(ra), len(rb))} rows differ")
    print(f"{len(ta)} tables, {len(ta) - differing} identical" + ("" if differing else " (all; the dates of writing aside)"))
    sys.exit(1 if differing else 0)


if __name__ == "__main__":
    main()
