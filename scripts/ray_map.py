#!/usr/bin/env python3
"""A map built on a Ray cluster: the two stages of `mapper build` that scale with the
number of images run as Ray tasks, each calling the `mapper` binary on its share, and one
machine (the one running this driver) then runs SfM and writes the bundle.

  1. describe: `mapper describe --share K/N` per task, each into a cache of its own;
  2. merge:    `mapper merge-caches` unites them (every row is keyed by content);
  3. match:    `mapper match --share K/N` per task, the pairs chosen from the merged cache
               exactly as the build chooses them, each into a cache of its own;
  4. merge:    the matches into the same cache;
  5. build:    `mapper build --cache MERGED`, which finds every network output and every
               pair's matches there, so it runs no network and matches nothing.

The bundle is the one a single `mapper build` writes from the same images and options.
Every node needs the `mapper` binary, the models and the images at the same paths, and
WORK on storage that all nodes share (docs/city-scale.md, "Mapping on a cluster").

  .venv/bin/python scripts/ray_map.py --images DIR --out MAP.db --work WORK
      [--address HOST:PORT] [--tasks N] [--task-cpus C] [--mapper PATH] [-- BUILD OPTIONS...]

BUILD OPTIONS are `mapper build`'s (--models, --profile, --intrinsics, --poses, --sfm, ...);
those that `mapper describe` and `mapper match` also take (the networks' and the pairs'
settings) are passed to the tasks too. Stage times go to WORK/report.json.
"""

import argparse
import json
import os
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def fail(message):
    print(f"ray_map.py: {message}", file=sys.stderr)
    sys.exit(1)


def command_flags(mapper, command):
    """The options of `mapper COMMAND` as {flag: takes_a_value}, read from its --help."""
    text = subprocess.run([mapper, command, "--help"], capture_output=True, text=True, check=True).stdout
    flags = {}
    for m in re.finditer(r"^\s+(?:-\w, )?(--[a-z0-9-]+)( <[^>]+>)?", text, re.M):
        flags[m.group(1)] = m.group(2) is not None
    return flags


def options_for(build_options, build_flags, accepted, own):
    """The build options that a task command also takes (not those the driver sets itself)."""
    picked, i = [], 0
    while i < len(build_options):
        arg = build_options[i]
        flag = arg.split("=", 1)[0]
        takes_value = build_flags.get(flag, False) and "=" not in arg
        if flag in accepted and flag not in own:
            picked.append(arg)
            if takes_value and i + 1 < len(build_options):
                picked.append(build_options[i + 1])
        i += 2 if takes_value else 1
    return picked


def run_logged(argv, log, env=None):
    """Runs a command with its output in `log`; its seconds, or an error naming the log."""
    started = time.monotonic()
    with open(log, "w") as out:
        code = subprocess.run(argv, stdout=out, stderr=subprocess.STDOUT, env=env).returncode
    seconds = time.monotonic() - started
    if code != 0:
        tail = Path(log).read_text(errors="replace").strip().splitlines()[-3:]
        raise RuntimeError(f"{' '.join(map(str, argv[:2]))} failed (exit {code}); {log}: " + " | ".join(tail))
    return seconds


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--images", required=True, type=Path, help="folder of database images (same path on every node)")
    parser.add_argument("--out", required=True, type=Path, help="the bundle to write")
    parser.add_argument("--work", required=True, type=Path, help="work folder on storage all nodes share")
    parser.add_argument("--address", default=None, help="Ray cluster address (HOST:PORT or 'auto'); default: a Ray instance on this machine only")
    parser.add_argument("--tasks", type=int, default=None, help="tasks per stage (default: the cluster's CPUs / --task-cpus)")
    parser.add_argument("--task-cpus", type=int, default=1, help="CPUs per task: its ONNX Runtime and matching threads (default 1)")
    parser.add_argument("--mapper", type=Path, default=ROOT / "target/release/mapper", help="the mapper binary (same path on every node)")
    parser.add_argument("build_options", nargs=argparse.REMAINDER, help="-- then mapper build's options")
    args = parser.parse_args()
    build_options = args.build_options[1:] if args.build_options[:1] == ["--"] else args.build_options
    if not args.mapper.is_file():
        fail(f"{args.mapper} not found: build it (scripts/setup.sh) or pass --mapper")
    if not args.images.is_dir():
        fail(f"image folder {args.images} does not exist or is not a folder")
    if args.task_cpus < 1:
        fail("--task-cpus must be at least 1")
    try:
        import ray
    except ImportError:
        fail("the Python package ray is missing: run scripts/setup.sh (it installs scripts/requirements.txt into .venv)")

    mapper, images = str(args.mapper.resolve()), str(args.images.resolve())
    work = args.work.resolve()
    for sub in ("describe", "match", "logs"):
        (work / sub).mkdir(parents=True, exist_ok=True)
    build_flags = command_flags(mapper, "build")
    unknown = [a for a in build_options if a.startswith("--") and a.split("=", 1)[0] not in build_flags]
    if unknown:
        fail(f"not options of mapper build: {' '.join(unknown)}")
    describe_options = options_for(build_options, build_flags, command_flags(mapper, "describe"), {"--images", "--cache", "--list", "--share", "--quiet"})
    match_options = options_for(build_options, build_flags, command_flags(mapper, "match"), {"--images", "--cache", "--out", "--share", "--quiet"})
    merged = work / "network_outputs.sqlite"

    ray.init(address=args.address, log_to_driver=False, configure_logging=False)
    cpus = int(ray.cluster_resources().get("CPU", 1))
    tasks = args.tasks or max(1, cpus // args.task_cpus)
    nodes = sum(1 for n in ray.nodes() if n.get("Alive"))
    print(f"ray_map: {nodes} nodes, {cpus} CPUs; {tasks} tasks per stage of {args.task_cpus} CPU each", file=sys.stderr)

    @ray.remote
    def task(argv, log, threads):
        env = dict(os.environ, SEMLOC_ORT_THREADS=str(threads), RAYON_NUM_THREADS=str(threads))
        seconds = run_logged(argv, log, env)
        return {"seconds": seconds, "node": ray.get_runtime_context().get_node_id(), "host": socket.gethostname()}

    def stage(name, argv_of):
        started = time.monotonic()
        refs = [task.options(num_cpus=args.task_cpus).remote(argv_of(k), str(work / "logs" / f"{name}_{k}.log"), args.task_cpus) for k in range(tasks)]
        try:
            results = ray.get(refs)
        except ray.exceptions.RayTaskError as e:
            fail(f"the {name} stage failed: {e.cause if hasattr(e, 'cause') else e}")
        wall = time.monotonic() - started
        print(f"ray_map: {name}: {tasks} tasks in {wall:.1f} s (task seconds {', '.join('%.1f' % r['seconds'] for r in results)})", file=sys.stderr)
        return {"wall_seconds": wall, "tasks": results}

    def merge(name, parts):
        return run_logged([mapper, "merge-caches", "--into", str(merged), *map(str, parts)], str(work / "logs" / f"merge_{name}.log"))

    report = {"nodes": nodes, "cpus": cpus, "tasks": tasks, "task_cpus": args.task_cpus, "stages": {}}
    started = time.monotonic()
    describe_parts = [work / "describe" / f"part_{k}_of_{tasks}.sqlite" for k in range(tasks)]
    match_parts = [work / "match" / f"part_{k}_of_{tasks}.sqlite" for k in range(tasks)]
    try:
        report["stages"]["describe"] = stage("describe", lambda k: [mapper, "describe", "--images", images, "--share", f"{k}/{tasks}", "--cache", str(describe_parts[k]), "--quiet", *describe_options])
        report["stages"]["merge features"] = {"wall_seconds": merge("features", describe_parts)}
        report["stages"]["match"] = stage("match", lambda k: [mapper, "match", "--images", images, "--cache", str(merged), "--out", str(match_parts[k]), "--share", f"{k}/{tasks}", "--quiet", *match_options])
        report["stages"]["merge matches"] = {"wall_seconds": merge("matches", match_parts)}
        build_report = work / "build.json"
        build = [mapper, "build", "--images", images, "--out", str(args.out), "--cache", str(merged), "--report", str(build_report), *build_options]
        report["stages"]["build"] = {"wall_seconds": run_logged(build, str(work / "logs" / "build.log"))}
    except RuntimeError as e:
        fail(str(e))
    report["total_seconds"] = time.monotonic() - started
    built = json.loads(build_report.read_text())
    report["build"] = built
    use = built.get("from_cache", {})
    if use.get("feature_sets_from_cache") != use.get("feature_sets") or use.get("pairs_from_cache") != use.get("pairs"):
        print(f"warning: the build computed what the tasks should have ({json.dumps(use)}): did an option of the build change the networks or the pairs?", file=sys.stderr)
    (work / "report.json").write_text(json.dumps(report, indent=2))
    stages = ", ".join(f"{name} {s['wall_seconds']:.1f} s" for name, s in report["stages"].items())
    print(f"ray_map: wrote {args.out} in {report['total_seconds']:.1f} s ({stages}); report {work / 'report.json'}", file=sys.stderr)


if __name__ == "__main__":
    main()
