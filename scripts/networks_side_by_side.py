#!/usr/bin/env python3
"""Does running a query's networks side by side on the cores save time?

The standard profile's query runs ALIKED, then the segmentation and the depth network,
one after the other, each with every core (ONNX Runtime intra-op threads). This times,
on one photo at the profile's sizes, the three run one after the other and ALIKED on one
Python thread beside the other two on another, for several thread counts and spinning
settings, each the median of --runs runs (docs/speed.md, issue 39).

    .venv/bin/python scripts/networks_side_by_side.py [--models target/models]
        [--image ../shared/data/strecha/Herz-Jesus-P25/images/0001.jpg] [--runs 5]
"""
import argparse
import os
import pathlib
import sys
import threading
import time
import tomllib

import numpy as np
import onnxruntime as ort
from PIL import Image

from quantize_models import network_input  # the toolkit's input contract, as the quantizer feeds it

ROOT = pathlib.Path(__file__).resolve().parent.parent


def session(path, threads, spinning):
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def median_seconds(run, runs):
    run()
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        run()
        times.append(time.perf_counter() - t)
    return sorted(times)[runs // 2]


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--models", type=pathlib.Path, default=ROOT / "target/models")
    p.add_argument("--image", type=pathlib.Path, default=ROOT.parent / "shared/data/strecha/Herz-Jesus-P25/images/0001.jpg")
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--extractor", default="aliked-n16", help="the extractor's name in the manifest (its -sparse rewrite is used when listed)")
    p.add_argument("--extractor-size", type=int, default=1024)
    p.add_argument("--segmentation-size", type=int, default=512)
    a = p.parse_args()
    manifest = a.models / "models.toml"
    if not manifest.is_file():
        sys.exit(f"networks_side_by_side: {manifest} missing (run scripts/setup.sh, or pass --models DIR)")
    if not a.image.is_file():
        sys.exit(f"networks_side_by_side: {a.image} is not a file (pass --image PHOTO)")
    entries = {m["name"]: m for m in tomllib.loads(manifest.read_text())["model"]}
    extractor = entries.get(f"{a.extractor}-sparse") or entries.get(a.extractor)
    depth = next((m for m in entries.values() if m.get("task") == "monocular_depth"), None)
    segmentation = next((m for m in entries.values() if m.get("task") == "semantic_segmentation"), None)
    for what, entry in ((a.extractor, extractor), ("a depth model", depth), ("a segmentation model", segmentation)):
        if entry is None:
            sys.exit(f"networks_side_by_side: no {what} in {manifest}")
    image = Image.open(a.image).convert("RGB")
    inputs = {
        "extractor": network_input(image, extractor, a.extractor_size),
        "depth": network_input(image, depth, a.extractor_size),
        "segmentation": network_input(image, segmentation, a.segmentation_size),
    }
    path = lambda m: (a.models / m["file"]).resolve()
    cores = len(os.sched_getaffinity(0))
    print(f"{extractor['name']} {inputs['extractor'].shape[2:]}, {depth['name']} {inputs['depth'].shape[2:]}, {segmentation['name']} {inputs['segmentation'].shape[2:]}; {cores} cores; median of {a.runs}")
    print("| extractor threads, spinning | depth + segmentation threads, spinning | one after the other, s | side by side, s |")
    print("|---|---|---|---|")
    for ta, sa, tb, sb in [(cores, True, cores, True), (cores, False, 1, False), (cores, True, 1, True), (1, True, 1, True), (cores, True, cores, True), (cores, False, 1, False)]:
        e, d, s = session(path(extractor), ta, sa), session(path(depth), tb, sb), session(path(segmentation), tb, sb)
        run_extractor = lambda: e.run(None, {e.get_inputs()[0].name: inputs["extractor"]})
        run_others = lambda: (d.run(None, {d.get_inputs()[0].name: inputs["depth"]}), s.run(None, {s.get_inputs()[0].name: inputs["segmentation"]}))

        def side_by_side():
            other = threading.Thread(target=run_others)
            other.start()
            run_extractor()
            other.join()

        one_after = median_seconds(lambda: (run_extractor(), run_others()), a.runs)
        both = median_seconds(side_by_side, a.runs)
        print(f"| {ta}, {'on' if sa else 'off'} | {tb}, {'on' if sb else 'off'} | {one_after:.2f} | {both:.2f} |", flush=True)


if __name__ == "__main__":
    main()
