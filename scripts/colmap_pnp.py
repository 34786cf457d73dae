#!/usr/bin/env python3
"""COLMAP's absolute pose (pycolmap.estimate_and_refine_absolute_pose, as hloc calls it)
on the correspondence sets written by `cargo bench -p shared --bench pnp`.

Usage: colmap_pnp.py SETS RESULTS MAX_ERROR_PX SEED

SETS is a flat little-endian float64 file (numpy.fromfile(dtype='<f8')), a sequence of
records, each
    HEADER_LEN values: n, COLMAP camera model id, width, height, params (zero padded to 8)
    n * 2 values: the pixels, row-major (x, y), in COLMAP's pixel convention
    n * 3 values: the world points, row-major (X, Y, Z)
RESULTS is written in the same flat float64 format, RESULT_LEN values per set:
    status (1: pose, 0: None, -1: raised), qw, qx, qy, qz, tx, ty, tz (cam_from_world),
    seconds (time.perf_counter around the call), num_inliers.

Options: COLMAP's defaults (confidence, trial counts, min inlier ratio, LO-RANSAC,
refinement), except ransac.max_error (the bench's threshold, the same as its own) and
ransac.random_seed (fixed, for repeatable runs); one thread.
"""

import sys
import time

import numpy as np
import pycolmap

HEADER_LEN = 12
RESULT_LEN = 10
MODEL_NAMES = {0: "SIMPLE_PINHOLE", 1: "PINHOLE", 2: "SIMPLE_RADIAL", 3: "RADIAL", 4: "OPENCV"}
NUM_PARAMS = {0: 3, 1: 4, 2: 4, 3: 5, 4: 8}


def read_sets(path):
    data = np.fromfile(path, dtype="<f8")
    sets, pos = [], 0
    while pos < data.size:
        if pos + HEADER_LEN > data.size:
            raise ValueError(f"{path}: truncated header at value {pos}")
        head = data[pos : pos + HEADER_LEN]
        n, model_id, width, height = int(head[0]), int(head[1]), int(head[2]), int(head[3])
        if model_id not in MODEL_NAMES:
            raise ValueError(f"{path}: unknown camera model id {model_id} at value {pos}")
        params = head[4 : 4 + NUM_PARAMS[model_id]].tolist()
        pos += HEADER_LEN
        end = pos + 5 * n
        if end > data.size:
            raise ValueError(f"{path}: truncated set at value {pos}")
        pixels = np.ascontiguousarray(data[pos : pos + 2 * n].reshape(n, 2))
        points = np.ascontiguousarray(data[pos + 2 * n : end].reshape(n, 3))
        pos = end
        camera = pycolmap.Camera(model=MODEL_NAMES[model_id], width=width, height=height, params=params)
        sets.append((pixels, points, camera))
    return sets


def main():
    if len(sys.argv) != 5:
        sys.exit(__doc__)
    sets_path, results_path, max_error, seed = sys.argv[1], sys.argv[2], float(sys.argv[3]), int(sys.argv[4])
    sets = read_sets(sets_path)

    options = pycolmap.AbsolutePoseEstimationOptions()
    options.ransac.max_error = max_error
    options.ransac.random_seed = seed
    options.ransac.num_threads = 1
    refinement = pycolmap.AbsolutePoseRefinementOptions()

    # Warm-up (first-call costs are not the solver's).
    if sets:
        pixels, points, camera = sets[0]
        pycolmap.estimate_and_refine_absolute_pose(pixels, points, camera, options, refinement)

    out = np.zeros((len(sets), RESULT_LEN), dtype="<f8")
    for i, (pixels, points, camera) in enumerate(sets):
        status, result = 0.0, None
        t0 = time.perf_counter()
        try:
            result = pycolmap.estimate_and_refine_absolute_pose(pixels, points, camera, options, refinement)
        except Exception as exc:  # any failure of the solver is a failure of this set
            status = -1.0
            print(f"colmap_pnp.py: set {i}: {type(exc).__name__}: {exc}", file=sys.stderr)
        seconds = time.perf_counter() - t0
        row = out[i]
        row[8] = seconds
        if result is not None:
            pose = result["cam_from_world"]
            x, y, z, w = pose.rotation.quat  # Eigen order: xyzw
            row[0] = 1.0
            row[1:5] = (w, x, y, z)
            row[5:8] = pose.translation
            row[9] = float(result["num_inliers"])
        else:
            row[0] = status
    out.tofile(results_path)


if __name__ == "__main__":
    main()
