#!/usr/bin/env python3
"""Peer localization baseline: plain COLMAP SIFT through pycolmap (written for 4.2.1).

    .venv/bin/python scripts/colmap_sift_peer.py --scene SCENE_DIR --work WORK_DIR \
        [--seed S] [--split M:R] [--out POSES_FILE] [--duplicates all|first]
        [--max-image-size N] [--reuse-database DB] [--verbose]

SCENE_DIR holds images/, intrinsics.txt (`name MODEL width height params...`, e.g.
`name PINHOLE w h fx fy cx cy`, COLMAP pixel convention) and poses.txt
(`name qw qx qy qz tx ty tz`, world-to-camera: x_cam = R(q) x_world + t), as the
Strecha scenes under shared/data/strecha.

Protocol (the same split as scripts/strecha.sh):

0. Split: the image file names sorted; index (from 0) % 3 != 1 -> map image,
   index % 3 == 1 -> query image (--split M:R: index % M == R -> query, as
   strecha.sh --split; default 3:1). Every image needs an intrinsics line, every map
   image a pose line; queries with a pose line are written to WORK_DIR/gt_queries.txt
   (the ground truth for `localizer eval`).
1. Extraction: a fresh COLMAP database WORK_DIR/database.db. Each image gets its own
   camera from intrinsics.txt (the given model and parameters, has_prior_focal_length
   set), a trivial rig and a trivial frame (camera_id = rig_id = image_id = frame_id =
   index + 1), written before extraction; pycolmap.extract_features then reads these
   cameras from the database. SIFT with COLMAP's defaults at full resolution
   (max_image_size = the largest image side, so nothing is downscaled; --max-image-size
   N detects on a copy whose longest side is at most N, COLMAP scaling the keypoints
   back to the image's pixels). The cameras are checked unchanged afterwards.
   With --reuse-database DB (the database.db of an earlier run on the same scene, with
   any seed and split), a copy of DB instead, its images and cameras checked the same
   way and its two-view geometries cleared: SIFT and its matching take no seed, so only
   the verification of stage 2 runs again (on DB's SIFT, at the size DB was extracted
   at).
2. Matching: pycolmap.match_exhaustive over all images, COLMAP's default matching and
   geometric verification (with known intrinsics COLMAP verifies with an essential
   matrix); only the verification RANSAC gets the seed. (On a reused database COLMAP
   finds every pair's raw matches there and only verifies them.)
3. Map: a pycolmap.Reconstruction of the map images only, registered at their known
   poses with their known cameras, and pycolmap.triangulate_points (COLMAP's
   point_triangulator: fixed frames, refine_intrinsics=False, image_names = the map
   images, so that the database cache, the tracks and the bundle adjustment of the 3D
   points never see a query). Written to WORK_DIR/map (COLMAP binary); the written
   model is re-read and its poses and cameras are checked equal to the input, and the
   mean reprojection error of the triangulated points is recomputed here.
4. Localization: for each query, the inlier matches of its verified two-view
   geometries with the map images; a query keypoint matched to a map keypoint that has
   a 3D point gives a 2D-3D correspondence. A query keypoint that reaches several
   distinct 3D points (through several map images) keeps all of them (--duplicates
   all, the default, as hloc does) or only the first one in map-image order
   (--duplicates first); the same 3D point reached twice counts once. Then
   pycolmap.estimate_and_refine_absolute_pose with the query's known camera, COLMAP's
   default estimation and refinement options (the focal length is not refined) except
   ransac.random_seed = S (and pycolmap.set_random_seed(S) for the whole run).
5. Output: the localized queries' poses to POSES_FILE (default WORK_DIR/poses.txt),
   `name qw qx qy qz tx ty tz` world-to-camera with 9 decimals (qw >= 0); a query
   without a pose is left out. Per query, stderr gets the number of 2D-3D
   correspondences, of inliers and the seconds (gathering + estimation); at the end,
   the seconds of each stage.

Bad input (missing folder or file, malformed line, an image without intrinsics, a map
image without a pose) stops with a message naming the file and exit status 1.
"""

import argparse
import os
import shutil
import sys
import time

import numpy as np
import pycolmap

PREFIX = "colmap_sift_peer: "
PYCOLMAP_VERSION = "4.2.1"
IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".ppm", ".pgm")


class PeerError(Exception):
    """A failure with a message meant for the user."""


def log(msg):
    print(PREFIX + msg, file=sys.stderr, flush=True)


# ----------------------------------------------------------------------------
# stage 0: input and split
# ----------------------------------------------------------------------------

def read_lines(path):
    """(line number, fields, line) of the non-empty, non-comment lines of a text file."""
    if not os.path.isfile(path):
        raise PeerError("missing file: %s" % path)
    rows = []
    with open(path) as f:
        for num, line in enumerate(f, 1):
            line = line.strip()
            if line and not line.startswith("#"):
                rows.append((num, line.split(), line))
    return rows


def read_intrinsics(path):
    """{name: pycolmap.Camera} from `name MODEL width height params...` lines."""
    cameras = {}
    for num, f, _ in read_lines(path):
        where = "%s:%d" % (path, num)
        if len(f) < 5:
            raise PeerError("%s: expected `name MODEL width height params...`, got %d fields" % (where, len(f)))
        name, model = f[0], f[1]
        if name in cameras:
            raise PeerError("%s: image %s is listed twice" % (where, name))
        try:
            width, height = int(f[2]), int(f[3])
            params = [float(v) for v in f[4:]]
        except ValueError:
            raise PeerError("%s: width, height and parameters must be numbers" % where)
        if width <= 0 or height <= 0 or not all(np.isfinite(params)):
            raise PeerError("%s: invalid size %dx%d or non-finite parameter" % (where, width, height))
        try:
            cam = pycolmap.Camera(model=model, width=width, height=height, params=params,
                                  has_prior_focal_length=True)
        except Exception as e:  # unknown model name
            raise PeerError("%s: camera model %r: %s" % (where, model, e))
        if not cam.verify_params():
            raise PeerError("%s: model %s takes %s, got %d parameters"
                            % (where, model, cam.params_info(), len(params)))
        cameras[name] = cam
    return cameras


def read_poses(path):
    """{name: (q = [qw, qx, qy, qz] normalised, t = [tx, ty, tz], the line as written)}."""
    poses = {}
    for num, f, line in read_lines(path):
        where = "%s:%d" % (path, num)
        if len(f) != 8:
            raise PeerError("%s: expected `name qw qx qy qz tx ty tz`, got %d fields" % (where, len(f)))
        if f[0] in poses:
            raise PeerError("%s: image %s is listed twice" % (where, f[0]))
        try:
            v = np.array([float(x) for x in f[1:]], dtype=np.float64)
        except ValueError:
            raise PeerError("%s: the pose values must be numbers" % where)
        norm = np.linalg.norm(v[:4])
        if not np.isfinite(v).all() or norm < 1e-9:
            raise PeerError("%s: non-finite value or zero quaternion" % where)
        poses[f[0]] = (v[:4] / norm, v[4:], line)
    return poses


def load_scene(scene_dir, modulus=3, remainder=1):
    """Image names, split (index % modulus == remainder -> query), cameras and poses of a
    scene folder."""
    if not os.path.isdir(scene_dir):
        raise PeerError("missing scene folder: %s" % scene_dir)
    image_dir = os.path.join(scene_dir, "images")
    if not os.path.isdir(image_dir):
        raise PeerError("missing image folder: %s" % image_dir)
    names = sorted(n for n in os.listdir(image_dir)
                   if os.path.isfile(os.path.join(image_dir, n)) and n.lower().endswith(IMAGE_EXTENSIONS))
    if len(names) < 3:
        raise PeerError("%s: need at least 3 images, found %d" % (image_dir, len(names)))
    intr_path = os.path.join(scene_dir, "intrinsics.txt")
    pose_path = os.path.join(scene_dir, "poses.txt")
    cameras = read_intrinsics(intr_path)
    poses = read_poses(pose_path)

    map_names = [n for i, n in enumerate(names) if i % modulus != remainder]
    query_names = [n for i, n in enumerate(names) if i % modulus == remainder]
    no_intr = [n for n in names if n not in cameras]
    if no_intr:
        raise PeerError("%s: no intrinsics line for %d image(s) of %s, e.g. %s"
                        % (intr_path, len(no_intr), image_dir, no_intr[0]))
    no_pose = [n for n in map_names if n not in poses]
    if no_pose:
        raise PeerError("%s: no pose line for %d map image(s), e.g. %s" % (pose_path, len(no_pose), no_pose[0]))
    return dict(image_dir=image_dir, names=names, map_names=map_names, query_names=query_names,
                cameras=cameras, poses=poses)


def rigid_from_pose(pose):
    q, t = pose[0], pose[1]
    qw, qx, qy, qz = q
    # pycolmap's Rotation3d takes (x, y, z, w)
    return pycolmap.Rigid3d(pycolmap.Rotation3d(np.array([qx, qy, qz, qw])), np.array(t, dtype=np.float64))


def format_pose(name, rigid):
    x, y, z, w = rigid.rotation.quat
    q = np.array([w, x, y, z])
    q = -q if q[0] < 0 else q
    t = np.asarray(rigid.translation)
    return name + " " + " ".join("%.9f" % v for v in list(q) + list(t))


def write_gt_queries(scene, path):
    """The poses.txt lines of the queries (those that have one, verbatim), for `localizer eval`."""
    n = 0
    with open(path, "w") as f:
        for name in scene["query_names"]:
            if name in scene["poses"]:
                f.write(scene["poses"][name][2] + "\n")
                n += 1
    return n


# ----------------------------------------------------------------------------
# stage 1: database and SIFT extraction
# ----------------------------------------------------------------------------

def image_ids(scene):
    return {name: i + 1 for i, name in enumerate(scene["names"])}


def camera_for(scene, name, camera_id):
    c = scene["cameras"][name]
    return pycolmap.Camera(camera_id=camera_id, model=c.model, width=c.width, height=c.height,
                           params=c.params, has_prior_focal_length=True)


def remove_database(path):
    for suffix in ("", "-wal", "-shm", "-journal"):
        if os.path.exists(path + suffix):
            os.remove(path + suffix)


def extract(scene, db_path, max_image_size=None):
    """Fresh database with the known cameras, then COLMAP SIFT at full resolution or on
    copies of at most `max_image_size` pixels a side."""
    ids = image_ids(scene)
    remove_database(db_path)
    with pycolmap.Database.open(db_path) as db:
        with pycolmap.DatabaseTransaction(db):
            for name in scene["names"]:
                iid = ids[name]
                cam = camera_for(scene, name, iid)
                db.write_camera(cam, use_camera_id=True)
                rig = pycolmap.Rig(rig_id=iid)
                rig.add_ref_sensor(cam.sensor_id)
                db.write_rig(rig, use_rig_id=True)
                image = pycolmap.Image(name=name, camera_id=iid, image_id=iid)
                db.write_image(image, use_image_id=True)
                frame = pycolmap.Frame(frame_id=iid, rig_id=iid)
                frame.add_data_id(image.data_id)
                db.write_frame(frame, use_frame_id=True)

    options = pycolmap.FeatureExtractionOptions()  # SIFT, COLMAP's defaults
    options.max_image_size = max_image_size or max(max(c.width, c.height) for c in scene["cameras"].values())
    # The images are already in the database with their cameras; the reader takes those.
    pycolmap.extract_features(db_path, scene["image_dir"], image_names=scene["names"],
                              camera_mode=pycolmap.CameraMode.PER_IMAGE,
                              extraction_options=options)
    check_database(scene, db_path, "extraction, max_image_size %d" % options.max_image_size)


def reuse_database(scene, source, db_path):
    """A copy of the database of an earlier run on the same scene, with any seed or split
    (SIFT extraction and descriptor matching take no seed; only the verification does):
    its keypoints, descriptors and raw matches are kept and its two-view geometries
    cleared, so that `match` verifies every pair again with this run's seed and matches
    nothing anew. The result is the same as a fresh run's."""
    if not os.path.isfile(source):
        raise PeerError("--reuse-database: no database at %s" % source)
    if os.path.realpath(source) == os.path.realpath(db_path):
        raise PeerError("--reuse-database: %s is this run's own database; give another run's" % source)
    remove_database(db_path)
    shutil.copyfile(source, db_path)
    try:
        check_database(scene, db_path, "reused from %s" % source, named=source)
    except PeerError:
        remove_database(db_path)
        raise
    with pycolmap.Database.open(db_path) as db:
        db.clear_two_view_geometries()


def check_database(scene, db_path, what, named=None):
    """Every image of the scene in the database with its known camera and SIFT keypoints;
    a message names the database as `named` (default db_path)."""
    ids = image_ids(scene)
    named = named or db_path
    with pycolmap.Database.open(db_path) as db:
        if db.num_images() != len(scene["names"]) or db.num_cameras() != len(scene["names"]):
            raise PeerError("%s: %d images / %d cameras, expected the scene's %d (a database of another scene?)"
                            % (named, db.num_images(), db.num_cameras(), len(scene["names"])))
        counts = {}
        for name in scene["names"]:
            iid = ids[name]
            if not db.exists_image(iid):
                raise PeerError("%s: no image %d (%s)" % (named, iid, name))
            image = db.read_image(iid)
            cam = db.read_camera(image.camera_id)
            want = scene["cameras"][name]
            if (image.name != name or image.camera_id != iid or cam.model != want.model
                    or (cam.width, cam.height) != (want.width, want.height)
                    or not np.array_equal(cam.params, want.params) or not cam.has_prior_focal_length):
                raise PeerError("%s: image %d is %s with camera %s, not %s with its known camera"
                                % (named, iid, image.name, cam.summary(), name))
            counts[name] = db.num_keypoints_for_image(iid)
            if counts[name] == 0:
                raise PeerError("%s: no SIFT features for %s (unreadable image, or its size differs from "
                                "intrinsics.txt?)" % (named, os.path.join(scene["image_dir"], name)))
    log("%s: %d images, keypoints per image min %d / median %d / max %d"
        % (what, len(counts), min(counts.values()), int(np.median(list(counts.values()))), max(counts.values())))


# ----------------------------------------------------------------------------
# stage 2: exhaustive matching with geometric verification
# ----------------------------------------------------------------------------

def match(db_path, seed):
    verification = pycolmap.TwoViewGeometryOptions()  # COLMAP's defaults
    verification.ransac.random_seed = seed
    pycolmap.match_exhaustive(db_path, matching_options=pycolmap.FeatureMatchingOptions(),
                              pairing_options=pycolmap.ExhaustivePairingOptions(),
                              verification_options=verification)
    with pycolmap.Database.open(db_path) as db:
        log("matching: %d matched pairs, %d verified pairs, %d inlier matches"
            % (db.num_matched_image_pairs(), db.num_verified_image_pairs(), db.num_inlier_matches()))


# ----------------------------------------------------------------------------
# stage 3: the map, triangulated at the known poses
# ----------------------------------------------------------------------------

def mean_reprojection_error(rec):
    """Mean pixel distance between the observations and the projections of their 3D
    points, computed here over all observations (COLMAP's compute_mean_reprojection_error
    averages the per-point mean errors instead, so it weights long tracks less)."""
    errors = []
    for image in rec.images.values():
        obs = [(p.xy, rec.points3D[p.point3D_id].xyz) for p in image.points2D if p.has_point3D()]
        if not obs:
            continue
        xy = np.array([o[0] for o in obs])
        world = np.array([o[1] for o in obs])
        cam_from_world = image.cam_from_world().matrix()
        in_cam = world @ cam_from_world[:, :3].T + cam_from_world[:, 3]
        proj = image.camera.img_from_cam(in_cam, check_cheirality=False)
        errors.append(np.linalg.norm(proj - xy, axis=1))
    return float(np.mean(np.concatenate(errors))) if errors else float("nan")


def check_map(rec, scene, where):
    """The map holds exactly the map images, at their known poses and cameras."""
    ids = image_ids(scene)
    names = sorted(im.name for im in rec.images.values())
    if names != sorted(scene["map_names"]):
        raise PeerError("%s: the map holds images %s, expected the map images %s" % (where, names, scene["map_names"]))
    worst_r = worst_t = 0.0
    for image in rec.images.values():
        if image.image_id != ids[image.name] or not image.has_pose:
            raise PeerError("%s: image %s has id %d (expected %d) or no pose"
                            % (where, image.name, image.image_id, ids[image.name]))
        want = rigid_from_pose(scene["poses"][image.name])
        got = image.cam_from_world()
        worst_r = max(worst_r, float(np.abs(got.rotation.matrix() - want.rotation.matrix()).max()))
        worst_t = max(worst_t, float(np.abs(np.asarray(got.translation) - np.asarray(want.translation)).max()))
        want_cam = scene["cameras"][image.name]
        if not np.array_equal(image.camera.params, want_cam.params) or image.camera.model != want_cam.model:
            raise PeerError("%s: camera of %s changed: %s" % (where, image.name, image.camera.summary()))
    if worst_r > 1e-9 or worst_t > 1e-9:
        raise PeerError("%s: map poses differ from poses.txt (max |dR| %.3g, max |dt| %.3g m)" % (where, worst_r, worst_t))
    return worst_r, worst_t


def triangulate(scene, db_path, map_dir, seed):
    ids = image_ids(scene)
    rec = pycolmap.Reconstruction()
    for name in scene["map_names"]:
        rec.add_camera_with_trivial_rig(camera_for(scene, name, ids[name]))  # rig_id = camera_id
        image = pycolmap.Image(name=name, camera_id=ids[name], image_id=ids[name])
        rec.add_image_with_trivial_frame(image, rigid_from_pose(scene["poses"][name]))  # frame_id = image_id

    options = pycolmap.IncrementalPipelineOptions()  # COLMAP's defaults, except:
    options.image_names = list(scene["map_names"])  # load only the map images from the database
    options.fix_existing_frames = True  # (triangulate_points sets this too)
    options.random_seed = seed
    options.mapper.random_seed = seed
    options.triangulation.random_seed = seed
    if os.path.isdir(map_dir):
        shutil.rmtree(map_dir)
    os.makedirs(map_dir)
    rec = pycolmap.triangulate_points(rec, db_path, scene["image_dir"], map_dir, clear_points=True,
                                      options=options, refine_intrinsics=False)
    if rec.num_points3D() == 0:
        raise PeerError("triangulation gave no 3D points for the %d map images" % len(scene["map_names"]))
    check_map(rec, scene, "triangulated map")

    # The written model, re-read: the same poses, and points2D = the database keypoints.
    written = pycolmap.Reconstruction(map_dir)
    worst_r, worst_t = check_map(written, scene, map_dir)
    with pycolmap.Database.open(db_path) as db:
        for image in written.images.values():
            if image.num_points2D() != db.num_keypoints_for_image(image.image_id):
                raise PeerError("%s: image %s has %d points2D but %d keypoints in the database"
                                % (map_dir, image.name, image.num_points2D(), db.num_keypoints_for_image(image.image_id)))
    ours = mean_reprojection_error(written)
    log("map: %d images at their known poses (written model vs poses.txt: max |dR| %.1e, max |dt| %.1e m), "
        "%d 3D points, %d observations, mean track length %.2f, mean reprojection error %.4f px "
        "per observation (COLMAP's, per point: %.4f px)"
        % (written.num_reg_images(), worst_r, worst_t, written.num_points3D(), written.compute_num_observations(),
           written.compute_mean_track_length(), ours, written.compute_mean_reprojection_error()))
    return written


# ----------------------------------------------------------------------------
# stage 4: localization of the queries
# ----------------------------------------------------------------------------

def query_geometries(db, query_ids, map_ids):
    """{query_id: [(map_id, inlier matches as (query kp, map kp))]} in map-id order."""
    out = {q: [] for q in query_ids}
    pair_ids, geometries = db.read_two_view_geometries()
    for pair_id, geometry in zip(pair_ids, geometries):
        id1, id2 = pycolmap.pair_id_to_image_pair(pair_id)  # the stored orientation
        m = np.asarray(geometry.inlier_matches)
        if len(m) == 0:
            continue
        if id1 in out and id2 in map_ids:
            out[id1].append((id2, m))
        elif id2 in out and id1 in map_ids:
            out[id2].append((id1, m[:, ::-1]))
    for q in out:
        out[q].sort(key=lambda x: x[0])
    return out


def correspondences(matches, point_ids, keypoints, points3D, duplicates):
    """2D-3D correspondences of one query: (pixels [n, 2], xyz [n, 3], number of
    query keypoints that reached more than one distinct 3D point)."""
    per_kp = {}  # query keypoint -> distinct 3D point ids, in map-image order
    for map_id, m in matches:
        ids = point_ids[map_id][m[:, 1]]
        for kp, pid in zip(m[:, 0].tolist(), ids.tolist()):
            if pid == pycolmap.INVALID_POINT3D_ID:
                continue
            lst = per_kp.setdefault(kp, [])
            if pid not in lst:
                lst.append(pid)
    pairs = []
    for kp, pids in per_kp.items():
        for pid in (pids if duplicates == "all" else pids[:1]):
            pairs.append((kp, pid))
    multi = sum(1 for pids in per_kp.values() if len(pids) > 1)
    if not pairs:
        return np.zeros((0, 2)), np.zeros((0, 3)), multi
    pixels = np.array([keypoints[kp, :2] for kp, _ in pairs], dtype=np.float64)
    xyz = np.array([points3D[pid].xyz for _, pid in pairs], dtype=np.float64)
    return pixels, xyz, multi


def localize(scene, db_path, rec, seed, duplicates):
    """{query name: cam_from_world} for the queries that got a pose."""
    ids = image_ids(scene)
    map_ids = {ids[n] for n in scene["map_names"]}
    # point3D id per map keypoint (INVALID_POINT3D_ID where none)
    point_ids = {iid: np.array([p.point3D_id for p in rec.images[iid].points2D], dtype=np.uint64)
                 for iid in map_ids}
    estimation = pycolmap.AbsolutePoseEstimationOptions()  # defaults: max_error 12 px, no focal
    estimation.ransac.random_seed = seed
    refinement = pycolmap.AbsolutePoseRefinementOptions()  # defaults: focal and extra params fixed
    poses = {}
    with pycolmap.Database.open(db_path) as db:
        geometries = query_geometries(db, [ids[n] for n in scene["query_names"]], map_ids)
        for name in scene["query_names"]:
            t0 = time.perf_counter()
            qid = ids[name]
            keypoints = db.read_keypoints(qid)
            pixels, xyz, multi = correspondences(geometries[qid], point_ids, keypoints, rec.points3D, duplicates)
            result = None
            if len(pixels) >= 3:
                result = pycolmap.estimate_and_refine_absolute_pose(pixels, xyz, scene["cameras"][name],
                                                                    estimation, refinement)
            seconds = time.perf_counter() - t0
            inliers = int(result["num_inliers"]) if result is not None else 0
            if result is not None:
                poses[name] = result["cam_from_world"]
            log("query %s: %d verified map images, %d 2D-3D correspondences (%d query keypoints with "
                "several 3D points), %d inliers, %.3f s%s"
                % (name, len(geometries[qid]), len(pixels), multi, inliers, seconds,
                   "" if result is not None else ", NOT localized"))
    return poses


# ----------------------------------------------------------------------------
# main
# ----------------------------------------------------------------------------

def run(args):
    t_start = time.perf_counter()
    pycolmap.logging.minloglevel = 0 if args.verbose else 2  # 2 = errors only
    pycolmap.logging.logtostderr = True
    pycolmap.set_random_seed(args.seed)
    if pycolmap.__version__ != PYCOLMAP_VERSION:
        log("warning: written for pycolmap %s, running with %s" % (PYCOLMAP_VERSION, pycolmap.__version__))

    scene = load_scene(os.path.abspath(args.scene), *args.split)
    work = os.path.abspath(args.work)
    os.makedirs(work, exist_ok=True)
    out = os.path.abspath(args.out) if args.out else os.path.join(work, "poses.txt")
    n_gt = write_gt_queries(scene, os.path.join(work, "gt_queries.txt"))
    log("pycolmap %s, scene %s: %d images, %d map, %d queries (%d with ground truth), seed %d, duplicates %s"
        % (pycolmap.__version__, args.scene, len(scene["names"]), len(scene["map_names"]),
           len(scene["query_names"]), n_gt, args.seed, args.duplicates))

    db_path = os.path.join(work, "database.db")
    secs = {}
    t = time.perf_counter()
    if args.reuse_database:
        reuse_database(scene, os.path.abspath(args.reuse_database), db_path)
    else:
        extract(scene, db_path, args.max_image_size)
    secs["extraction"] = time.perf_counter() - t
    t = time.perf_counter()
    match(db_path, args.seed)
    secs["matching"] = time.perf_counter() - t
    t = time.perf_counter()
    rec = triangulate(scene, db_path, os.path.join(work, "map"), args.seed)
    secs["triangulation"] = time.perf_counter() - t
    t = time.perf_counter()
    poses = localize(scene, db_path, rec, args.seed, args.duplicates)
    secs["localization"] = time.perf_counter() - t

    os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
    with open(out + ".tmp", "w") as f:
        for name in scene["query_names"]:
            if name in poses:
                f.write(format_pose(name, poses[name]) + "\n")
    os.replace(out + ".tmp", out)
    secs["total"] = time.perf_counter() - t_start
    log("localized %d of %d queries -> %s" % (len(poses), len(scene["query_names"]), out))
    log("seconds: " + ", ".join("%s %.2f" % kv for kv in secs.items()))


def parse_split(text):
    """`M:R` -> (M, R), with M >= 2 and 0 <= R < M."""
    try:
        modulus, remainder = (int(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError("expected M:R (e.g. 3:1), got %r" % text)
    if modulus < 2 or not 0 <= remainder < modulus:
        raise argparse.ArgumentTypeError("need M >= 2 and 0 <= R < M, got %r" % text)
    return modulus, remainder


def main(argv):
    p = argparse.ArgumentParser(description="COLMAP SIFT peer localization baseline (see the docstring).")
    p.add_argument("--scene", required=True, help="scene folder with images/, intrinsics.txt, poses.txt")
    p.add_argument("--work", required=True, help="work folder (database.db, map/, poses.txt, gt_queries.txt)")
    p.add_argument("--seed", type=int, default=0, help="RANSAC / PRNG seed (default 0)")
    p.add_argument("--split", type=parse_split, default=(3, 1), metavar="M:R",
                   help="the images whose index %% M == R are the queries (default 3:1)")
    p.add_argument("--out", help="output poses file (default WORK/poses.txt)")
    p.add_argument("--duplicates", choices=("all", "first"), default="all",
                   help="a query keypoint reaching several 3D points keeps all (default) or the first")
    p.add_argument("--max-image-size", type=int, metavar="N",
                   help="detect SIFT on copies of at most N pixels a side (default: full resolution)")
    p.add_argument("--reuse-database", metavar="DB",
                   help="the database.db of an earlier run on the same scene (any seed or split): its SIFT "
                        "features (at the size they were extracted at) and raw matches instead of extracting "
                        "and matching again")
    p.add_argument("--verbose", action="store_true", help="COLMAP's own log on stderr")
    args = p.parse_args(argv)
    if args.seed < 0:
        p.error("--seed must be >= 0")
    if args.max_image_size is not None and args.max_image_size < 16:
        p.error("--max-image-size must be at least 16")
    if args.max_image_size is not None and args.reuse_database:
        p.error("--max-image-size applies to extraction, which --reuse-database skips; give one of them")
    try:
        run(args)
    except PeerError as e:
        log("error: %s" % e)
        return 1
    except Exception as e:  # pycolmap raises RuntimeError / ValueError on failed checks
        log("error: %s: %s" % (type(e).__name__, str(e).strip() or "(no message)"))
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
