#!/usr/bin/env python3
"""COLMAP structure-from-motion helper of the `mapper` binary (pycolmap 4.2.1).

    .venv/bin/python scripts/colmap_sfm.py WORK_DIR

The Rust side extracts keypoints and matches itself and writes them to WORK_DIR
in a small exchange format; this script turns them into a COLMAP model:

1. a fresh COLMAP database, written through pycolmap's own Database API (so the
   schema is always the one pycolmap expects): cameras with the given ids, one
   trivial rig per camera (rig_id = camera_id), images with the given ids, one
   trivial frame per image (frame_id = image_id), keypoints and raw matches;
2. geometric verification of exactly the listed pairs (the only pairs that get
   matches in the database): COLMAP's two-view RANSAC, or at known poses an
   epipolar check of each match (mode "triangulate")
3. either SfM from scratch (mode "incremental": COLMAP's incremental mapper;
   "global": global SfM, GLOMAP's rotation averaging and global positioning;
   "hierarchical": the scene partitioned into overlapping clusters, each
   reconstructed incrementally, then merged; the largest reconstruction is
   kept), triangulation at fixed, known poses and intrinsics (mode
   "triangulate"), or an existing model continued with new images (mode
   "extend", `mapper update`: the model at existing_model is the start, its
   images' poses and cameras are held fixed; the images it does not have are
   registered by incremental SfM, or, when every image has cam_from_world (the
   new ones surveyed, the model's own at the model's poses), verified and
   triangulated at those poses like mode "triangulate", the model's points
   kept and their tracks extended);
4. the model in COLMAP binary format (cameras.bin, images.bin, points3D.bin,
   rigs.bin, frames.bin) under output_path, checked after writing: every image
   keeps its given image_id and camera_id, and its points2D are its keypoint
   file in order, so a track element (image_id, point2D_idx) indexes row
   point2D_idx of that image's keypoint file.

Input, all paths relative to WORK_DIR -- sfm_input.json:

    {"run_id": "any string, echoed in the output",
     "mode": "incremental" | "global" | "hierarchical" | "triangulate" | "extend",
     "existing_model": "existing" (mode "extend" only: a COLMAP model, text or
                       binary, with the same image and camera ids, whose points2D
                       are the images' keypoint files in order),
     "database_path": "database.db", "output_path": "model", "image_path": "images",
     "cameras": [{"camera_id": 1, "model": "SIMPLE_RADIAL", "width": 1024, "height": 768,
                  "params": [f, cx, cy, k], "has_prior_focal_length": false}],
     "images": [{"image_id": 1, "name": "a.jpg", "camera_id": 1,
                 "keypoints": "keypoints/1.bin", "num_keypoints": 5000,
                 "cam_from_world": null | {"qvec": [qw, qx, qy, qz], "tvec": [tx, ty, tz]}}],
     "pairs": [{"image_id1": 1, "image_id2": 2, "matches": "matches/1_2.bin", "num_matches": 800}],
     "options": {"min_num_matches": 15, "refine_focal_length": true, "refine_extra_params": true,
                 "max_reprojection_error": 4.0, "num_threads": 2, "seed": 0,
                 "min_model_size": 3, "multiple_models": false}}

Keypoint files: raw little-endian float32, num_keypoints x 2 (x, y), COLMAP pixel
convention (the centre of the first pixel is (0.5, 0.5)). Match files: raw
little-endian uint32, num_matches x 2 (keypoint index in image_id1, keypoint
index in image_id2). cam_from_world is the world-to-camera transform, quaternion
(w, x, y, z). Camera models: SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV.

Output: WORK_DIR/sfm_output.json, {"ok": true, "run_id": .., "registered_images": N,
"num_points3D": P, "verified_pairs": K, "mean_reprojection_error": e,
"seconds": {"database": .., "verification": .., "mapping": .., "camera_audit": ..},
"camera_audit": null | {"checked": N, "reregistered": [{"name", "moved", "agreement"}],
"dropped": [names], "weak": [names], "tight_error_px": e, "least_agreeing": [..],
"seconds": s} (after SfM from scratch: audit_cameras), "pycolmap_version": ".."}, or {"ok": false, "run_id": .., "error": "..."} with exit
code 1. The run_id is the input's, so that a caller never takes an output left by
another run for its own. Progress lines go to stderr as they happen, prefixed
"colmap_sfm: " ("colmap_sfm: warning: " for warnings). pycolmap's own logging is
silenced (errors only) unless SEMLOC_VERBOSE=1. The script was written for
pycolmap PYCOLMAP_VERSION and warns when it runs with another.
"""

import json
import math
import os
import shutil
import sys
import tempfile
import time
import traceback

import numpy as np

PREFIX = "colmap_sfm: "
# The pycolmap release this script was written and tested for (scripts/requirements.txt).
PYCOLMAP_VERSION = "4.2.1"
SUPPORTED_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV")
MODEL_FILES = ("cameras", "images", "points3D", "rigs", "frames")
DEFAULT_OPTIONS = {
    "min_num_matches": 15,
    "refine_focal_length": True,
    "refine_extra_params": True,
    "max_reprojection_error": 4.0,
    "num_threads": -1,
    "seed": 0,
    "min_model_size": 3,
    "multiple_models": False,
}


class SfmError(Exception):
    """A failure with a message meant for the user."""


def log(msg):
    print(PREFIX + msg, file=sys.stderr, flush=True)


def write_json_atomic(path, obj):
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=2)
        f.write("\n")
    os.replace(tmp, path)


# ----------------------------------------------------------------------------
# input
# ----------------------------------------------------------------------------

def _req(d, key, what):
    if not isinstance(d, dict) or key not in d:
        raise SfmError("sfm_input.json: %s is missing '%s'" % (what, key))
    return d[key]


def _as_int(v, what):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or int(v) != v:
        raise SfmError("sfm_input.json: %s must be an integer, got %r" % (what, v))
    return int(v)


def _inside(work_dir, rel, what):
    if not isinstance(rel, str) or not rel:
        raise SfmError("sfm_input.json: %s must be a non-empty relative path" % what)
    return os.path.normpath(os.path.join(work_dir, rel))


def load_input(work_dir):
    path = os.path.join(work_dir, "sfm_input.json")
    if not os.path.isfile(path):
        raise SfmError("no sfm_input.json in %s" % work_dir)
    try:
        with open(path) as f:
            cfg = json.load(f)
    except ValueError as e:
        raise SfmError("sfm_input.json is not valid JSON: %s" % e)
    if not isinstance(cfg, dict):
        raise SfmError("sfm_input.json must hold a JSON object")

    mode = _req(cfg, "mode", "the input")
    if mode not in ("incremental", "global", "hierarchical", "triangulate", "extend"):
        raise SfmError("sfm_input.json: mode must be 'incremental', 'global', 'hierarchical', 'triangulate' or 'extend', got %r"
                       % mode)
    existing_model = None
    if mode == "extend":
        existing_model = _inside(work_dir, _req(cfg, "existing_model", "the input (mode 'extend')"), "existing_model")
        if not os.path.isdir(existing_model):
            raise SfmError("sfm_input.json: existing_model %s is not a directory" % existing_model)

    opts = dict(DEFAULT_OPTIONS)
    user_opts = cfg.get("options") or {}
    if not isinstance(user_opts, dict):
        raise SfmError("sfm_input.json: options must be an object")
    opts.update({k: v for k, v in user_opts.items() if v is not None})
    for k in ("min_num_matches", "num_threads", "seed", "min_model_size"):
        opts[k] = _as_int(opts[k], "options.%s" % k)
    opts["max_reprojection_error"] = float(opts["max_reprojection_error"])
    for k in ("refine_focal_length", "refine_extra_params", "multiple_models"):
        opts[k] = bool(opts[k])
    if opts["min_num_matches"] < 1:
        raise SfmError("sfm_input.json: options.min_num_matches must be >= 1")
    if not opts["max_reprojection_error"] > 0:
        raise SfmError("sfm_input.json: options.max_reprojection_error must be > 0")
    if opts["num_threads"] == 0:
        opts["num_threads"] = -1

    cameras = {}
    for i, c in enumerate(_req(cfg, "cameras", "the input") or []):
        what = "cameras[%d]" % i
        cid = _as_int(_req(c, "camera_id", what), what + ".camera_id")
        if cid in cameras:
            raise SfmError("sfm_input.json: camera_id %d is listed twice" % cid)
        if not 0 < cid < 2 ** 31 - 1:
            raise SfmError("sfm_input.json: camera_id %d out of range (1 .. 2^31-2)" % cid)
        model = _req(c, "model", what)
        if model not in SUPPORTED_MODELS:
            raise SfmError("sfm_input.json: camera %d has model %r; supported: %s"
                           % (cid, model, ", ".join(SUPPORTED_MODELS)))
        w = _as_int(_req(c, "width", what), what + ".width")
        h = _as_int(_req(c, "height", what), what + ".height")
        if w <= 0 or h <= 0:
            raise SfmError("sfm_input.json: camera %d has size %dx%d" % (cid, w, h))
        params = [float(p) for p in _req(c, "params", what)]
        if not all(math.isfinite(p) for p in params):
            raise SfmError("sfm_input.json: camera %d has non-finite params" % cid)
        cameras[cid] = dict(camera_id=cid, model=model, width=w, height=h, params=params,
                            has_prior_focal_length=bool(c.get("has_prior_focal_length", False)))
    if not cameras:
        raise SfmError("sfm_input.json: no cameras")

    images, names = {}, set()
    for i, im in enumerate(_req(cfg, "images", "the input") or []):
        what = "images[%d]" % i
        iid = _as_int(_req(im, "image_id", what), what + ".image_id")
        if iid in images:
            raise SfmError("sfm_input.json: image_id %d is listed twice" % iid)
        if not 0 < iid < 2 ** 31 - 1:
            raise SfmError("sfm_input.json: image_id %d out of range (1 .. 2^31-2)" % iid)
        name = _req(im, "name", what)
        if not isinstance(name, str) or not name or any(ch in name for ch in "\n\r\0"):
            raise SfmError("sfm_input.json: image %d has an invalid name %r" % (iid, name))
        if name in names:
            raise SfmError("sfm_input.json: image name %r is used twice" % name)
        names.add(name)
        cid = _as_int(_req(im, "camera_id", what), what + ".camera_id")
        if cid not in cameras:
            raise SfmError("sfm_input.json: image %d (%s) refers to unknown camera_id %d" % (iid, name, cid))
        pose = im.get("cam_from_world")
        if pose is not None:
            q = [float(v) for v in _req(pose, "qvec", what + ".cam_from_world")]
            t = [float(v) for v in _req(pose, "tvec", what + ".cam_from_world")]
            if len(q) != 4 or len(t) != 3 or not all(math.isfinite(v) for v in q + t):
                raise SfmError("sfm_input.json: image %d (%s): cam_from_world needs qvec[4] and tvec[3]"
                               % (iid, name))
            n = math.sqrt(sum(v * v for v in q))
            if not n > 1e-9:
                raise SfmError("sfm_input.json: image %d (%s): zero quaternion" % (iid, name))
            pose = dict(qvec=[v / n for v in q], tvec=t)
        images[iid] = dict(image_id=iid, name=name, camera_id=cid,
                           keypoints=_inside(work_dir, _req(im, "keypoints", what), what + ".keypoints"),
                           num_keypoints=_as_int(_req(im, "num_keypoints", what), what + ".num_keypoints"),
                           cam_from_world=pose)
    if len(images) < 2:
        raise SfmError("sfm_input.json: need at least 2 images, got %d" % len(images))
    missing = [im["name"] for im in images.values() if im["cam_from_world"] is None]
    if mode == "triangulate" and missing:
        raise SfmError("mode 'triangulate' needs cam_from_world for every image; missing for %d image(s), e.g. %s"
                       % (len(missing), missing[0]))
    if mode == "extend" and missing and len(missing) < len(images):
        raise SfmError("mode 'extend' takes cam_from_world for every image (new images at known poses) or for "
                       "none (registered by SfM); missing for %d of %d image(s), e.g. %s"
                       % (len(missing), len(images), missing[0]))

    pairs = []
    for i, p in enumerate(cfg.get("pairs") or []):
        what = "pairs[%d]" % i
        i1 = _as_int(_req(p, "image_id1", what), what + ".image_id1")
        i2 = _as_int(_req(p, "image_id2", what), what + ".image_id2")
        for x in (i1, i2):
            if x not in images:
                raise SfmError("sfm_input.json: %s refers to unknown image_id %d" % (what, x))
        if i1 == i2:
            raise SfmError("sfm_input.json: %s matches image %d with itself" % (what, i1))
        pairs.append(dict(image_id1=i1, image_id2=i2,
                          matches=_inside(work_dir, _req(p, "matches", what), what + ".matches"),
                          num_matches=_as_int(_req(p, "num_matches", what), what + ".num_matches")))

    return dict(mode=mode, cameras=cameras, images=images, pairs=pairs, options=opts,
                known_poses=not missing,
                existing_model=existing_model,
                database_path=_inside(work_dir, cfg.get("database_path", "database.db"), "database_path"),
                output_path=_inside(work_dir, cfg.get("output_path", "model"), "output_path"),
                image_path=_inside(work_dir, cfg.get("image_path", "images"), "image_path"))


def read_raw(path, dtype, count, what):
    if not os.path.isfile(path):
        raise SfmError("%s: file not found: %s" % (what, path))
    expected = count * 2 * np.dtype(dtype).itemsize
    size = os.path.getsize(path)
    if size != expected:
        raise SfmError("%s: %s has %d bytes, expected %d (= %d x 2 x %d)"
                       % (what, path, size, expected, count, np.dtype(dtype).itemsize))
    return np.fromfile(path, dtype=dtype).reshape(count, 2)


# ----------------------------------------------------------------------------
# pycolmap objects
# ----------------------------------------------------------------------------

def make_camera(pycolmap, c):
    cam = pycolmap.Camera(camera_id=c["camera_id"], model=c["model"], width=c["width"],
                          height=c["height"], params=c["params"],
                          has_prior_focal_length=c["has_prior_focal_length"])
    if not cam.verify_params():
        raise SfmError("camera %d: model %s takes %s, got %d params %s"
                       % (c["camera_id"], c["model"], cam.params_info(), len(c["params"]), c["params"]))
    return cam


def make_pose(pycolmap, pose):
    qw, qx, qy, qz = pose["qvec"]
    # pycolmap's Rotation3d takes the quaternion in (x, y, z, w) order
    return pycolmap.Rigid3d(pycolmap.Rotation3d(np.array([qx, qy, qz, qw], dtype=np.float64)),
                            np.array(pose["tvec"], dtype=np.float64))


def camera_sensor(pycolmap, camera_id):
    return pycolmap.sensor_t(pycolmap.SensorType.CAMERA, camera_id)


def remove_database(path):
    for suffix in ("", "-wal", "-shm", "-journal"):
        if os.path.exists(path + suffix):
            os.remove(path + suffix)


def build_database(pycolmap, inp):
    """Fresh database with cameras, trivial rigs, images, trivial frames,
    keypoints and matches. Returns the keypoints per image_id and the written
    pairs as {(image_id1, image_id2): unique matches}."""
    db_path = inp["database_path"]
    os.makedirs(os.path.dirname(db_path) or ".", exist_ok=True)
    remove_database(db_path)
    images = inp["images"]
    keypoints = {}
    for iid, im in images.items():
        kp = read_raw(im["keypoints"], "<f4", im["num_keypoints"], "image %d (%s) keypoints" % (iid, im["name"]))
        if not np.isfinite(kp).all():
            raise SfmError("image %d (%s): keypoints contain NaN or infinity" % (iid, im["name"]))
        keypoints[iid] = np.ascontiguousarray(kp, dtype=np.float32)

    # Merge pairs listed twice (also as (b, a)) into one per unordered pair,
    # in the orientation of the first listing.
    merged = {}
    for p in inp["pairs"]:
        i1, i2 = p["image_id1"], p["image_id2"]
        m = read_raw(p["matches"], "<u4", p["num_matches"], "pair %d-%d matches" % (i1, i2)).astype(np.int64)
        for col, iid in ((0, i1), (1, i2)):
            if len(m) and m[:, col].max() >= len(keypoints[iid]):
                raise SfmError("pair %d-%d: match index %d out of range for image %d (%s), which has %d keypoints"
                               % (i1, i2, int(m[:, col].max()), iid, images[iid]["name"], len(keypoints[iid])))
        key = (min(i1, i2), max(i1, i2))
        if key in merged:
            a, b, prev = merged[key]
            if (a, b) != (i1, i2):
                m = m[:, ::-1]
            merged[key] = (a, b, np.concatenate([prev, m]))
        else:
            merged[key] = (i1, i2, m)

    written = {}
    db = pycolmap.Database.open(db_path)
    try:
        with pycolmap.DatabaseTransaction(db):
            for cid, c in sorted(inp["cameras"].items()):
                got = db.write_camera(make_camera(pycolmap, c), use_camera_id=True)
                if got != cid:
                    raise SfmError("database assigned camera_id %d instead of %d" % (got, cid))
                rig = pycolmap.Rig(rig_id=cid)
                rig.add_ref_sensor(camera_sensor(pycolmap, cid))
                db.write_rig(rig, use_rig_id=True)
            for iid, im in sorted(images.items()):
                image = pycolmap.Image(name=im["name"], camera_id=im["camera_id"], image_id=iid)
                got = db.write_image(image, use_image_id=True)
                if got != iid:
                    raise SfmError("database assigned image_id %d instead of %d" % (got, iid))
                frame = pycolmap.Frame(frame_id=iid, rig_id=im["camera_id"])
                frame.add_data_id(image.data_id)
                db.write_frame(frame, use_frame_id=True)
                db.write_keypoints(iid, keypoints[iid])
            for key in sorted(merged):
                i1, i2, m = merged[key]
                # unique (idx1, idx2) rows; COLMAP stores the pair once and
                # swaps the columns itself when image_id1 > image_id2
                m = np.unique(m, axis=0) if len(m) else m
                if len(m) == 0:
                    continue
                db.write_matches(i1, i2, np.ascontiguousarray(m, dtype=np.uint32))
                written[(i1, i2)] = m
        # read back what pycolmap stored
        stored = {im.image_id: im for im in db.read_all_images()}
        for iid, im in images.items():
            s = stored.get(iid)
            if s is None or s.name != im["name"] or s.camera_id != im["camera_id"]:
                raise SfmError("database check failed for image %d (%s)" % (iid, im["name"]))
            if db.num_keypoints_for_image(iid) != im["num_keypoints"]:
                raise SfmError("database check failed: image %d has %d keypoints stored, expected %d"
                               % (iid, db.num_keypoints_for_image(iid), im["num_keypoints"]))
        log("database: %d cameras, %d images, %d keypoints, %d matched pairs, %d raw matches"
            % (db.num_cameras(), db.num_images(), db.num_keypoints(), db.num_matched_image_pairs(),
               db.num_matches()))
    finally:
        db.close()
    return keypoints, written


def verify(pycolmap, inp, pairs_written):
    """Geometric verification of the pairs that have matches in the database
    (exactly the listed pairs). Returns the number of verified pairs."""
    opts = inp["options"]
    db_path = inp["database_path"]
    if not pairs_written:
        return 0
    tvg = pycolmap.TwoViewGeometryOptions()
    tvg.min_num_inliers = opts["min_num_matches"]
    tvg.ransac.random_seed = opts["seed"]
    # One geometric verification of all pairs with matches. The database only
    # holds matches of the listed pairs, so this is the same set of pairs as
    # verify_matches(db, pairs_file) would verify, but it takes num_threads
    # (verify_matches has no thread option) and needs no pairs text file
    # (whose space-separated lines break on image names with spaces).
    pycolmap.geometric_verification(
        db_path,
        verifier_options=pycolmap.GeometricVerifierOptions(num_threads=opts["num_threads"]),
        pairing_options=pycolmap.ExistingMatchedPairingOptions(),
        two_view_geometry_options=tvg)
    db = pycolmap.Database.open(db_path)
    try:
        _, inliers = db.read_two_view_geometry_num_inliers()
        n_verified = sum(1 for n in inliers if n >= opts["min_num_matches"])
        n_inl = sum(n for n in inliers if n >= opts["min_num_matches"])
    finally:
        db.close()
    log("verification: %d of %d pairs verified, %d inlier matches"
        % (n_verified, len(pairs_written), n_inl))
    return n_verified


def verify_with_poses(pycolmap, inp, keypoints, pairs_written):
    """Geometric verification at known poses and intrinsics (mode "triangulate"):
    a match is an inlier when both keypoints lie within max_reprojection_error
    pixels of their epipolar lines under the given relative pose. This replaces
    COLMAP's two-view RANSAC (E, F and H fits with up to 10,000 trials per pair,
    about 70 ms a pair), which would estimate geometry that is already known,
    with one vectorised check; hloc's triangulation does the same. Two cameras
    far apart at one height, looking the same way (two look-alike streets), pass
    it with matches along the same rows, and no inlier ratio tells them apart;
    so at known poses the mapper pairs images by pose, not by global descriptor
    (docs/city-scale.md, "Look-alike streets"). Returns the number of verified
    pairs."""
    opts = inp["options"]
    max_error = opts["max_reprojection_error"]
    cameras = {cid: make_camera(pycolmap, c) for cid, c in inp["cameras"].items()}
    images = inp["images"]
    poses = {iid: make_pose(pycolmap, im["cam_from_world"]) for iid, im in images.items()}
    n_verified = n_inliers = 0
    db = pycolmap.Database.open(inp["database_path"])
    try:
        with pycolmap.DatabaseTransaction(db):
            for (i1, i2), m in sorted(pairs_written.items()):
                cam1, cam2 = cameras[images[i1]["camera_id"]], cameras[images[i2]["camera_id"]]
                relative = poses[i2] * poses[i1].inverse()  # cam2_from_cam1
                r = relative.rotation.matrix()
                t = np.asarray(relative.translation, dtype=np.float64)
                tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
                e = tx @ r
                # normalised image coordinates (lens distortion removed), as rays z = 1
                x1 = np.hstack([cam1.cam_from_img(keypoints[i1][m[:, 0]].astype(np.float64)), np.ones((len(m), 1))])
                x2 = np.hstack([cam2.cam_from_img(keypoints[i2][m[:, 1]].astype(np.float64)), np.ones((len(m), 1))])
                line2 = x1 @ e.T  # epipolar lines in image 2
                line1 = x2 @ e  # and in image 1
                residual = np.abs(np.sum(x2 * line2, axis=1))
                with np.errstate(divide="ignore", invalid="ignore"):
                    d2 = residual / np.hypot(line2[:, 0], line2[:, 1]) * cam2.mean_focal_length()
                    d1 = residual / np.hypot(line1[:, 0], line1[:, 1]) * cam1.mean_focal_length()
                inliers = np.isfinite(d1) & np.isfinite(d2) & (np.maximum(d1, d2) <= max_error)
                if inliers.sum() < opts["min_num_matches"]:
                    continue
                k1 = np.linalg.inv(cam1.calibration_matrix())
                k2 = np.linalg.inv(cam2.calibration_matrix())
                geometry = pycolmap.TwoViewGeometry()
                geometry.config = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
                geometry.E = e
                geometry.F = k2.T @ e @ k1
                geometry.cam2_from_cam1 = relative
                geometry.inlier_matches = np.ascontiguousarray(m[inliers], dtype=np.uint32)
                db.write_two_view_geometry(i1, i2, geometry)
                n_verified += 1
                n_inliers += int(inliers.sum())
    finally:
        db.close()
    log("verification at the known poses: %d of %d pairs verified, %d inlier matches"
        % (n_verified, len(pairs_written), n_inliers))
    return n_verified


def pipeline_options(pycolmap, inp):
    opts = inp["options"]
    o = pycolmap.IncrementalPipelineOptions()
    o.min_num_matches = opts["min_num_matches"]
    o.ba_refine_focal_length = opts["refine_focal_length"]
    o.ba_refine_extra_params = opts["refine_extra_params"]
    o.ba_refine_principal_point = False
    o.num_threads = opts["num_threads"]
    o.random_seed = opts["seed"]
    o.min_model_size = opts["min_model_size"]
    o.multiple_models = opts["multiple_models"]
    o.extract_colors = False  # colours are computed on the Rust side
    o.image_path = inp["image_path"]
    err = opts["max_reprojection_error"]
    o.mapper.filter_max_reproj_error = err
    o.triangulation.merge_max_reproj_error = err
    o.triangulation.complete_max_reproj_error = err
    return o


def run_incremental(pycolmap, inp, scratch):
    o = pipeline_options(pycolmap, inp)
    recs = pycolmap.incremental_mapping(inp["database_path"], inp["image_path"], scratch, o)
    return largest(recs, inp)


def run_global(pycolmap, inp, scratch):
    """Global SfM (GLOMAP in COLMAP): rotation averaging over the verified pairs, then
    global positioning of cameras and points, bundle adjustment, retriangulation."""
    opts = inp["options"]
    o = pycolmap.GlobalPipelineOptions()
    o.min_num_matches = opts["min_num_matches"]
    o.num_threads = opts["num_threads"]
    o.random_seed = opts["seed"]
    o.min_model_size = opts["min_model_size"]
    o.multiple_models = opts["multiple_models"]
    o.image_path = inp["image_path"]
    o.mapper.num_threads = opts["num_threads"]
    o.mapper.random_seed = opts["seed"]
    o.mapper.bundle_adjustment.refine_focal_length = opts["refine_focal_length"]
    o.mapper.bundle_adjustment.refine_extra_params = opts["refine_extra_params"]
    o.mapper.bundle_adjustment.refine_principal_point = False
    # This machine has no GPU: the CPU solvers, without trying CUDA first.
    o.mapper.global_positioning.use_gpu = False
    o.mapper.bundle_adjustment.ceres.use_gpu = False
    err = opts["max_reprojection_error"]
    o.mapper.retriangulation.merge_max_reproj_error = err
    o.mapper.retriangulation.complete_max_reproj_error = err
    # GLOMAP's final retriangulation (the incremental triangulator over every image, then
    # rounds of bundle adjustment over every point) takes most of its time at 1,000
    # views; triangulating at its poses and one bundle adjustment instead was no faster
    # (docs/city-scale.md, "SfM at district size").
    recs = pycolmap.global_mapping(inp["database_path"], inp["image_path"], scratch, o)
    return largest(recs, inp)


def run_hierarchical(pycolmap, inp, scratch):
    """Hierarchical SfM: overlapping clusters of the scene graph, each reconstructed with
    the incremental mapper's options, merged into one model."""
    o = pycolmap.HierarchicalPipelineOptions()
    o.incremental_options = pipeline_options(pycolmap, inp)
    o.num_threads = inp["options"]["num_threads"]
    o.image_path = inp["image_path"]
    recs = pycolmap.hierarchical_mapping(inp["database_path"], inp["image_path"], scratch, o)
    return largest(recs, inp)


def largest(recs, inp):
    """The largest of the reconstructions (most registered images, then points); an
    error when there is none with two images and a point."""
    n_total = len(inp["images"])
    if not recs:
        raise SfmError("no reconstruction: only 0 of %d images could be registered; check that the images overlap"
                       % n_total)
    best = max(recs.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()))
    sizes = sorted((r.num_reg_images() for r in recs.values()), reverse=True)
    log("mapping: %d model(s) with %s registered images; keeping the largest" % (len(recs), sizes))
    if best.num_reg_images() < 2 or best.num_points3D() == 0:
        raise SfmError("no reconstruction: only %d of %d images could be registered; check that the images overlap"
                       % (best.num_reg_images(), n_total))
    return best


def run_triangulate(pycolmap, inp, out_dir):
    rec = pycolmap.Reconstruction()
    for cid, c in sorted(inp["cameras"].items()):
        # rig_id = camera_id, the same trivial rig as in the database
        rec.add_camera_with_trivial_rig(make_camera(pycolmap, c))
    for iid, im in sorted(inp["images"].items()):
        image = pycolmap.Image(name=im["name"], camera_id=im["camera_id"], image_id=iid)
        # frame_id = image_id, registered with the given pose; keypoints come
        # from the database
        rec.add_image_with_trivial_frame(image, make_pose(pycolmap, im["cam_from_world"]))
    o = pipeline_options(pycolmap, inp)
    o.load_all_images = True  # keep images without verified pairs in the model
    o.fix_existing_frames = True
    rec = pycolmap.triangulate_points(rec, inp["database_path"], inp["image_path"], out_dir,
                                      clear_points=True, options=o, refine_intrinsics=False)
    if rec.num_points3D() == 0:
        raise SfmError("triangulation gave no 3D points (%d images, %d pairs); check the matches and poses"
                       % (rec.num_reg_images(), len(inp["pairs"])))
    return rec


def load_existing(pycolmap, inp):
    """The model that mode "extend" continues, and its image ids, checked against
    the input's images."""
    existing = pycolmap.Reconstruction(inp["existing_model"])
    old_ids = set(existing.reg_image_ids())
    for iid in old_ids:
        want = inp["images"].get(iid)
        if want is None or want["name"] != existing.images[iid].name:
            raise SfmError("existing model: image %d (%s) is not the input's image %d"
                           % (iid, existing.images[iid].name, iid))
    return existing, old_ids


def run_extend_at_poses(pycolmap, inp, scratch):
    """The existing model continued with new images at their known poses: they are
    added to it as given, and points are triangulated with every pose fixed, the
    model's points kept (clear_points=False) so that new observations extend their
    tracks."""
    rec, old_ids = load_existing(pycolmap, inp)
    for cid, c in sorted(inp["cameras"].items()):
        if cid not in rec.cameras:
            rec.add_camera_with_trivial_rig(make_camera(pycolmap, c))
    for iid, im in sorted(inp["images"].items()):
        if iid in old_ids:
            continue
        image = pycolmap.Image(name=im["name"], camera_id=im["camera_id"], image_id=iid)
        rec.add_image_with_trivial_frame(image, make_pose(pycolmap, im["cam_from_world"]))
    o = pipeline_options(pycolmap, inp)
    o.load_all_images = True
    o.fix_existing_frames = True
    n_before = rec.num_points3D()
    rec = pycolmap.triangulate_points(rec, inp["database_path"], inp["image_path"], scratch,
                                      clear_points=False, options=o, refine_intrinsics=False)
    log("extend at known poses: %d new images placed, %d points (%d before)"
        % (len(inp["images"]) - len(old_ids), rec.num_points3D(), n_before))
    return rec


def run_extend(pycolmap, inp, scratch):
    """The existing model continued with the images it does not have: its frames
    (poses) and its cameras stay fixed in bundle adjustment, so the map's frame
    does not move; new images are registered against its points and new points
    triangulated."""
    existing, old_ids = load_existing(pycolmap, inp)
    o = pipeline_options(pycolmap, inp)
    o.fix_existing_frames = True
    # Map images with no pair to a new image have no correspondences in the database;
    # COLMAP must load them anyway, or continuing the model fails on their points
    # (IndexError: unordered_map::at).
    o.load_all_images = True
    # The map's cameras stay as they are; a new image's own camera may be refined
    # when the options ask for it (its focal is a guess).
    o.constant_cameras = set(existing.images[iid].camera_id for iid in old_ids)
    o.multiple_models = False
    recs = pycolmap.incremental_mapping(inp["database_path"], inp["image_path"], scratch, o,
                                        input_path=inp["existing_model"])
    if not recs:
        raise SfmError("continuing the existing model gave no reconstruction")
    rec = max(recs.values(), key=lambda r: len(old_ids & set(r.reg_image_ids())))
    missing = old_ids - set(rec.reg_image_ids())
    if missing:
        raise SfmError("continuing the existing model lost %d of its images (e.g. %s)"
                       % (len(missing), existing.images[sorted(missing)[0]].name))
    new = set(rec.reg_image_ids()) - old_ids
    log("extend: %d of %d new images registered, %d points"
        % (len(new), len(inp["images"]) - len(old_ids), rec.num_points3D()))
    return rec


def clear_model_files(out_dir):
    for base in MODEL_FILES:
        for ext in (".bin", ".txt"):
            p = os.path.join(out_dir, base + ext)
            if os.path.isfile(p):
                os.remove(p)
    p = os.path.join(out_dir, "project.ini")
    if os.path.isfile(p):
        os.remove(p)


def check_written_model(pycolmap, inp, out_dir):
    """Re-read the written model and check ids, cameras and points2D."""
    for base in ("cameras", "images", "points3D"):
        if not os.path.isfile(os.path.join(out_dir, base + ".bin")):
            raise SfmError("model check failed: %s.bin was not written to %s" % (base, out_dir))
    rec = pycolmap.Reconstruction()
    rec.read_binary(out_dir)
    by_name = {im["name"]: im for im in inp["images"].values()}
    for iid, image in rec.images.items():
        want = by_name.get(image.name)
        if want is None:
            raise SfmError("model check failed: unknown image %r in the output" % image.name)
        if iid != want["image_id"] or image.camera_id != want["camera_id"]:
            raise SfmError("model check failed: image %r has image_id %d / camera_id %d, expected %d / %d"
                           % (image.name, iid, image.camera_id, want["image_id"], want["camera_id"]))
        if image.num_points2D() != want["num_keypoints"]:
            raise SfmError("model check failed: image %r has %d points2D, expected its %d keypoints"
                           % (image.name, image.num_points2D(), want["num_keypoints"]))
    for cid in rec.cameras:
        if cid not in inp["cameras"]:
            raise SfmError("model check failed: unknown camera_id %d in the output" % cid)
    return rec


# ----------------------------------------------------------------------------
# camera audit (after SfM from scratch)
# ----------------------------------------------------------------------------

# A camera agrees with the model when its pose explains about as many of its 2D-3D
# correspondences as a pose estimated afresh from them: bundle adjustment refined both
# on the same points, so a camera in the right place explains as many. Counted twice:
# within the model's own mean reprojection error, where a camera some centimetres off
# already explains fewer (at 1,000 views of the synthetic street the 999 cameras within
# 1.5 cm explain at least 0.97 of the fresh pose's count, one 6.8 cm off 0.35), and
# within the reprojection limit, where a camera metres off explains almost none.
AUDIT_MIN_AGREEMENT = 0.9
AUDIT_MIN_GROSS_AGREEMENT = 0.5


def points_per_keypoint(rec, keypoints):
    """For each registered image, the 3D point observed by each keypoint as a row of the
    returned coordinates (-1: none), read from the points' tracks: one pass over the
    points, not over every keypoint, and no model lookup per correspondence later."""
    ids = {iid: np.full(len(keypoints[iid]), -1, dtype=np.int64) for iid in rec.reg_image_ids()}
    xyz = np.empty((rec.num_points3D(), 3), dtype=np.float64)
    for row, point in enumerate(rec.points3D.values()):
        xyz[row] = point.xyz
        for el in point.track.elements:
            seen = ids.get(el.image_id)
            if seen is not None:
                seen[el.point2D_idx] = row
    return ids, xyz


def correspondences_2d3d(rec, keypoints, verified):
    """For each registered image, its (keypoint, 3D point) correspondences: its own
    observations and, through every verified pair's inlier matches, the points that the
    matched keypoints of the other image observe. The second kind does not depend on
    the image's own pose, so a camera placed wrongly still has the correspondences that
    place it right. Returns them as (keypoint, row of xyz) per image, and xyz."""
    ids, xyz = points_per_keypoint(rec, keypoints)
    found = {iid: [] for iid in ids}
    for iid, row in ids.items():
        own = np.flatnonzero(row >= 0)
        found[iid].append(np.stack([own, row[own]], axis=1))
    for (i1, i2), m in verified.items():
        if i1 not in ids or i2 not in ids or not len(m):
            continue
        for a, b, ca, cb in ((i1, i2, 0, 1), (i2, i1, 1, 0)):
            p = ids[b][m[:, cb]]
            keep = p >= 0
            found[a].append(np.stack([m[keep, ca].astype(np.int64), p[keep]], axis=1))
    return {iid: np.unique(np.concatenate(parts), axis=0) for iid, parts in found.items()}, xyz


def read_verified_matches(pycolmap, db_path):
    db = pycolmap.Database.open(db_path)
    try:
        pair_ids, geometries = db.read_two_view_geometries()
    finally:
        db.close()
    verified = {}
    for pair_id, g in zip(pair_ids, geometries):
        m = np.asarray(g.inlier_matches, dtype=np.int64)
        if len(m):
            verified[pycolmap.pair_id_to_image_pair(pair_id)] = m
    return verified


def explained(camera, cam_from_world, points2d, points3d, keypoint_ids, max_error):
    """The keypoints (distinct) whose 3D point the pose projects within max_error px."""
    r = cam_from_world.rotation.matrix()
    t = np.asarray(cam_from_world.translation, dtype=np.float64)
    in_cam = points3d @ r.T + t
    front = in_cam[:, 2] > 1e-9
    err = np.full(len(points2d), np.inf)
    if front.any():
        proj = camera.img_from_cam(in_cam[front], check_cheirality=False)
        err[front] = np.linalg.norm(proj - points2d[front], axis=1)
    return len(np.unique(keypoint_ids[np.isfinite(err) & (err <= max_error)]))


def check_camera(pycolmap, rec, iid, corr, xyz, keypoints, max_error, tight_error, seed):
    """One camera's verdict: the keypoints its pose explains and those a pose estimated
    afresh (LO-RANSAC PnP and refinement, intrinsics as the model has them) explains,
    within max_error and within tight_error pixels, and how far apart the two poses'
    centres are (model units)."""
    image = rec.images[iid]
    camera = rec.cameras[image.camera_id]
    k = corr[iid]
    points2d = keypoints[iid][k[:, 0]].astype(np.float64)
    points3d = xyz[k[:, 1]]
    count = lambda pose, error: explained(camera, pose, points2d, points3d, k[:, 0], error)
    verdict = dict(current=count(image.cam_from_world(), max_error), current_tight=count(image.cam_from_world(), tight_error),
                   fresh=0, fresh_tight=0, shift=None, pose=None)
    est = pycolmap.AbsolutePoseEstimationOptions()
    est.ransac.max_error = max_error
    est.ransac.random_seed = seed
    fresh = None
    if len(k) >= 6:
        fresh = pycolmap.estimate_and_refine_absolute_pose(points2d, points3d, camera, est,
                                                           pycolmap.AbsolutePoseRefinementOptions())
    if fresh is not None:
        pose = fresh["cam_from_world"]
        verdict.update(fresh=count(pose, max_error), fresh_tight=count(pose, tight_error), pose=pose,
                       shift=float(np.linalg.norm(pose.inverse().translation - image.projection_center())))
    return verdict


def agreement(verdict):
    return verdict["current_tight"] / max(verdict["fresh_tight"], 1)


def grossly_disagrees(verdict):
    return verdict["current"] < AUDIT_MIN_GROSS_AGREEMENT * verdict["fresh"]


def disagrees(verdict, min_inliers):
    return verdict["fresh"] >= min_inliers and (grossly_disagrees(verdict) or agreement(verdict) < AUDIT_MIN_AGREEMENT)


def audit_cameras(pycolmap, inp, rec, keypoints):
    """After SfM from scratch, every registered camera is checked against the rest of
    the model (check_camera). Global SfM places a camera from rotation averaging and
    global positioning over every pair at once, and at 1,000 views of a street it has
    put one metres off while its neighbours sat within 1 cm (docs/city-scale.md).

    A camera that disagrees is taken out of the model (its observations with it) and
    registered again, as COLMAP's incremental mapper registers a new image: PnP from its
    correspondences with the rest of the model, its points triangulated, local bundle
    adjustment. A camera that cannot be registered again, or still explains under half
    of what a fresh pose explains, is dropped. Returns the audit's
    record: how many were checked, which were registered again (with how far they
    moved) and which were dropped, by name."""
    t0 = time.time()
    opts = inp["options"]
    max_error = opts["max_reprojection_error"]
    mapper_options = pycolmap.IncrementalMapperOptions()
    min_inliers = mapper_options.abs_pose_min_num_inliers
    verified = read_verified_matches(pycolmap, inp["database_path"])
    corr, xyz = correspondences_2d3d(rec, keypoints, verified)
    # the tight count's limit: the model's own mean reprojection error (SfM's residual
    # as it is on these images and features), at most max_error
    tight_error = min(max_error, rec.compute_mean_reprojection_error())
    check = lambda iid: check_camera(pycolmap, rec, iid, corr, xyz, keypoints, max_error, tight_error, opts["seed"])
    verdicts = {iid: check(iid) for iid in corr}
    suspects = sorted(iid for iid, v in verdicts.items() if disagrees(v, min_inliers))
    weak = sorted(iid for iid, v in verdicts.items() if v["fresh"] < min_inliers)
    record = dict(checked=len(verdicts), reregistered=[], dropped=[],
                  weak=[inp["images"][i]["name"] for i in weak])
    record["tight_error_px"] = tight_error
    # the five cameras that agree least, as a measure of how near the threshold a model is
    record["least_agreeing"] = [dict(name=inp["images"][i]["name"], agreement=agreement(verdicts[i]),
                                     explained=verdicts[i]["current_tight"], of=verdicts[i]["fresh_tight"],
                                     shift=verdicts[i]["shift"])
                                for i in sorted(verdicts, key=lambda i: agreement(verdicts[i]))[:5]]
    for iid in suspects:
        v = verdicts[iid]
        log("camera audit: %s explains %d of the %d correspondences that a fresh pose explains within %.2f px "
            "(%d of %d within %.1f px; the fresh pose is %.3g units away); registering it again"
            % (inp["images"][iid]["name"], v["current_tight"], v["fresh_tight"], tight_error, v["current"], v["fresh"],
               max_error, v["shift"]))
    if suspects:
        db = pycolmap.Database.open(inp["database_path"])
        try:
            cache_options = pycolmap.DatabaseCacheOptions()
            cache_options.min_num_matches = opts["min_num_matches"]
            cache_options.load_all_images = True
            cache = pycolmap.DatabaseCache.create(db, cache_options)
        finally:
            db.close()
        before = {iid: rec.images[iid].projection_center().copy() for iid in suspects}
        for iid in suspects:
            rec.deregister_frame(rec.images[iid].frame_id)
        mapper = pycolmap.IncrementalMapper(cache)
        mapper.begin_reconstruction(rec)
        mapper_options.abs_pose_max_error = max_error
        mapper_options.abs_pose_refine_focal_length = False
        mapper_options.abs_pose_refine_extra_params = False
        mapper_options.num_threads = opts["num_threads"]
        mapper_options.random_seed = opts["seed"]
        tri = pycolmap.IncrementalTriangulatorOptions()
        tri.merge_max_reproj_error = tri.complete_max_reproj_error = max_error
        ba = pycolmap.BundleAdjustmentOptions()
        ba.refine_focal_length = ba.refine_extra_params = ba.refine_principal_point = False
        placed = [iid for iid in suspects if mapper.register_next_image(mapper_options, iid)]
        for iid in placed:
            mapper.triangulate_image(tri, iid)
            mapper.iterative_local_refinement(2, 0.001, mapper_options, ba, tri, iid)
        mapper.end_reconstruction(False)
        # the same check again, on the model as it is now
        corr, xyz = correspondences_2d3d(rec, keypoints, verified)
        for iid in suspects:
            name = inp["images"][iid]["name"]
            v = check(iid) if iid in corr else None
            if v is None or v["fresh"] < min_inliers or grossly_disagrees(v):
                if rec.exists_image(iid) and rec.images[iid].has_pose:
                    rec.deregister_frame(rec.images[iid].frame_id)
                record["dropped"].append(name)
                log("camera audit: %s could not be placed again; dropped from the model" % name)
            else:
                moved = float(np.linalg.norm(rec.images[iid].projection_center() - before[iid]))
                record["reregistered"].append(dict(name=name, moved=moved, agreement=agreement(v)))
                log("camera audit: %s registered again: it explains %d of %d, moved %.3g units"
                    % (name, v["current_tight"], v["fresh_tight"], moved))
    record["seconds"] = round(time.time() - t0, 3)
    log("camera audit: %d cameras checked in %.1f s, %d registered again, %d dropped, %d too weakly seen to check"
        % (record["checked"], record["seconds"], len(record["reregistered"]), len(record["dropped"]), len(weak)))
    return rec, record


# ----------------------------------------------------------------------------
# main
# ----------------------------------------------------------------------------

def run(work_dir):
    t_start = time.time()
    inp = load_input(work_dir)
    import pycolmap  # after the input check: a broken input fails fast

    verbose = os.environ.get("SEMLOC_VERBOSE", "") == "1"
    pycolmap.logging.minloglevel = 0 if verbose else 2  # 2 = errors only
    pycolmap.logging.logtostderr = True  # never log files
    pycolmap.set_random_seed(inp["options"]["seed"])
    if pycolmap.__version__ != PYCOLMAP_VERSION:
        log("warning: this script was written for pycolmap %s but runs with %s; its database and "
            "model calls may behave differently (scripts/setup.sh installs %s)"
            % (PYCOLMAP_VERSION, pycolmap.__version__, PYCOLMAP_VERSION))

    log("pycolmap %s, mode %s: %d images, %d cameras, %d pairs"
        % (pycolmap.__version__, inp["mode"], len(inp["images"]), len(inp["cameras"]), len(inp["pairs"])))
    secs = {}

    t = time.time()
    keypoints, pairs_written = build_database(pycolmap, inp)
    secs["database"] = time.time() - t

    t = time.time()
    if inp["known_poses"]:
        n_verified = verify_with_poses(pycolmap, inp, keypoints, pairs_written)
    else:
        n_verified = verify(pycolmap, inp, pairs_written)
    secs["verification"] = time.time() - t
    if n_verified == 0 and inp["mode"] == "extend":
        raise SfmError("none of the %d image pairs with a new image passed geometric verification "
                       "(min_num_matches %d): the new images do not overlap the map"
                       % (len(inp["pairs"]), inp["options"]["min_num_matches"]))
    if n_verified == 0 and inp["mode"] in ("incremental", "global", "hierarchical"):
        raise SfmError("no reconstruction: none of the %d image pairs passed geometric verification "
                       "(min_num_matches %d); check that the images overlap"
                       % (len(inp["pairs"]), inp["options"]["min_num_matches"]))
    if n_verified == 0:
        raise SfmError("triangulation impossible: none of the %d image pairs passed geometric verification "
                       "(min_num_matches %d)" % (len(inp["pairs"]), inp["options"]["min_num_matches"]))

    os.makedirs(inp["image_path"], exist_ok=True)
    out_dir = inp["output_path"]
    os.makedirs(out_dir, exist_ok=True)
    clear_model_files(out_dir)
    scratch = tempfile.mkdtemp(prefix=".colmap_sfm_", dir=work_dir)
    try:
        t = time.time()
        if inp["mode"] == "incremental":
            rec = run_incremental(pycolmap, inp, scratch)
        elif inp["mode"] == "global":
            rec = run_global(pycolmap, inp, scratch)
        elif inp["mode"] == "hierarchical":
            rec = run_hierarchical(pycolmap, inp, scratch)
        elif inp["mode"] == "extend" and inp["known_poses"]:
            rec = run_extend_at_poses(pycolmap, inp, scratch)
        elif inp["mode"] == "extend":
            rec = run_extend(pycolmap, inp, scratch)
        else:
            rec = run_triangulate(pycolmap, inp, scratch)
        secs["mapping"] = time.time() - t
        audit = None
        if inp["mode"] in ("incremental", "global", "hierarchical"):
            rec, audit = audit_cameras(pycolmap, inp, rec, keypoints)
            secs["camera_audit"] = audit["seconds"]
    finally:
        shutil.rmtree(scratch, ignore_errors=True)

    rec.write_binary(out_dir)
    rec = check_written_model(pycolmap, inp, out_dir)
    result = {
        "ok": True,
        "registered_images": int(rec.num_reg_images()),
        "num_points3D": int(rec.num_points3D()),
        "verified_pairs": int(n_verified),
        "mean_reprojection_error": float(rec.compute_mean_reprojection_error()),
        "seconds": {k: round(v, 3) for k, v in secs.items()},
        "camera_audit": audit,
        "pycolmap_version": pycolmap.__version__,
    }
    log("done in %.2f s: %d of %d images registered, %d points, mean reprojection error %.3f px -> %s"
        % (time.time() - t_start, result["registered_images"], len(inp["images"]), result["num_points3D"],
           result["mean_reprojection_error"], out_dir))
    return result


def main(argv):
    if len(argv) != 2 or argv[1] in ("-h", "--help"):
        print(__doc__, file=sys.stderr)
        print("usage: colmap_sfm.py WORK_DIR", file=sys.stderr)
        return 2
    work_dir = os.path.abspath(argv[1])
    if not os.path.isdir(work_dir):
        log("error: %s is not a directory" % work_dir)
        return 1
    out_json = os.path.join(work_dir, "sfm_output.json")
    run_id = read_run_id(work_dir)

    def finish(record):
        record["run_id"] = run_id
        write_json_atomic(out_json, record)

    # Written first so that a hard crash inside COLMAP (abort) leaves a clear
    # record instead of a stale or missing result.
    finish({"ok": False,
            "error": "colmap_sfm.py did not finish (crashed or was killed); "
                     "rerun with SEMLOC_VERBOSE=1 for COLMAP's log"})
    try:
        result = run(work_dir)
    except SfmError as e:
        log("error: %s" % e)
        finish({"ok": False, "error": str(e)})
        return 1
    except Exception as e:  # pycolmap raises RuntimeError/ValueError on failed checks
        if os.environ.get("SEMLOC_VERBOSE", "") == "1":
            traceback.print_exc()
        msg = "%s: %s" % (type(e).__name__, str(e).strip() or "(no message)")
        log("error: %s" % msg)
        finish({"ok": False, "error": msg})
        return 1
    finish(result)
    return 0


def read_run_id(work_dir):
    """The input's run_id, or None when there is no readable one (the input check
    reports what is wrong with the input)."""
    try:
        with open(os.path.join(work_dir, "sfm_input.json")) as f:
            run_id = json.load(f).get("run_id")
        return run_id if isinstance(run_id, str) else None
    except (OSError, ValueError, AttributeError):
        return None


if __name__ == "__main__":
    sys.exit(main(sys.argv))
