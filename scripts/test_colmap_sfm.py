#!/usr/bin/env python3
"""End-to-end test of scripts/colmap_sfm.py on a synthetic scene made in numpy.

    .venv/bin/python scripts/test_colmap_sfm.py [--keep] [--workdir DIR]

Builds a scene (random 3D points seen by 8 PINHOLE f=500 640x480 cameras on an
arc), writes the exchange format of colmap_sfm.py (sfm_input.json, raw float32
keypoints, raw uint32 matches with 0.5 px noise, shuffled keypoint order,
distractor keypoints and random outlier matches, non-contiguous image and camera
ids, names listed out of id order), runs the script in every mode and checks:

- incremental, global and hierarchical: all images registered, small reprojection error, camera centres
  agree with the truth up to a similarity, focal length recovered when unknown;
- triangulate: fixed true poses and intrinsics come back unchanged, triangulated
  points lie close to the true points (identified through their tracks);
- both: images.bin (parsed here by an independent reader of the binary format)
  has the given image_id / camera_id per name, and points3D.bin track elements
  use the given keypoint indices (point2D_idx = row in that image's keypoint file);
- failure: a scene whose images do not overlap gives ok=false and exit code 1.

Exit code 0 when every check passes. Needs only numpy (and pycolmap in the
script under test).
"""

import argparse
import json
import os
import shutil
import struct
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
SCRIPT = os.path.join(HERE, "colmap_sfm.py")

W, H, F = 640, 480, 500.0
CX, CY = W / 2.0, H / 2.0


# ----------------------------------------------------------------------------
# geometry helpers
# ----------------------------------------------------------------------------

def look_at(center, target, up=(0.0, -1.0, 0.0)):
    """World-to-camera rotation for a camera at `center` looking at `target`
    (COLMAP camera frame: x right, y down, z forward)."""
    z = np.asarray(target, float) - center
    z /= np.linalg.norm(z)
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])  # rows: camera axes in world coords


def rotmat_to_qvec(R):
    """Rotation matrix -> quaternion (w, x, y, z) with w >= 0."""
    m = R
    t = np.trace(m)
    if t > 0:
        s = np.sqrt(t + 1.0) * 2
        w = 0.25 * s
        x = (m[2, 1] - m[1, 2]) / s
        y = (m[0, 2] - m[2, 0]) / s
        z = (m[1, 0] - m[0, 1]) / s
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        w = (m[2, 1] - m[1, 2]) / s
        x = 0.25 * s
        y = (m[0, 1] + m[1, 0]) / s
        z = (m[0, 2] + m[2, 0]) / s
    elif m[1, 1] > m[2, 2]:
        s = np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        w = (m[0, 2] - m[2, 0]) / s
        x = (m[0, 1] + m[1, 0]) / s
        y = 0.25 * s
        z = (m[1, 2] + m[2, 1]) / s
    else:
        s = np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        w = (m[1, 0] - m[0, 1]) / s
        x = (m[0, 2] + m[2, 0]) / s
        y = (m[1, 2] + m[2, 1]) / s
        z = 0.25 * s
    q = np.array([w, x, y, z])
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def qvec_to_rotmat(q):
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def umeyama(src, dst):
    """Similarity (s, R, t) with dst ~ s R src + t."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    U, S, Vt = np.linalg.svd(b.T @ a / len(src))
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    var = (a ** 2).sum() / len(src)
    s = np.trace(np.diag(S) @ D) / var
    t = mu_d - s * R @ mu_s
    return s, R, t


# ----------------------------------------------------------------------------
# independent readers of the COLMAP binary model (what the Rust side parses)
# ----------------------------------------------------------------------------

CAMERA_MODEL_NUM_PARAMS = {0: ("SIMPLE_PINHOLE", 3), 1: ("PINHOLE", 4),
                           2: ("SIMPLE_RADIAL", 4), 3: ("RADIAL", 5),
                           4: ("OPENCV", 8)}


def read_cameras_bin(path):
    cams = {}
    with open(path, "rb") as f:
        (n,) = struct.unpack("<Q", f.read(8))
        for _ in range(n):
            cid, model, w, h = struct.unpack("<iiQQ", f.read(24))
            name, npar = CAMERA_MODEL_NUM_PARAMS[model]
            params = struct.unpack("<%dd" % npar, f.read(8 * npar))
            cams[cid] = dict(model=name, width=w, height=h, params=np.array(params))
        assert f.read() == b"", "trailing bytes in cameras.bin"
    return cams


def read_images_bin(path):
    imgs = {}
    with open(path, "rb") as f:
        (n,) = struct.unpack("<Q", f.read(8))
        for _ in range(n):
            iid = struct.unpack("<I", f.read(4))[0]
            q = np.array(struct.unpack("<4d", f.read(32)))
            t = np.array(struct.unpack("<3d", f.read(24)))
            cid = struct.unpack("<I", f.read(4))[0]
            name = b""
            while True:
                c = f.read(1)
                if c == b"\x00":
                    break
                name += c
            (np2,) = struct.unpack("<Q", f.read(8))
            rec = np.frombuffer(f.read(24 * np2),
                                dtype=[("x", "<f8"), ("y", "<f8"), ("p3d", "<i8")])
            imgs[iid] = dict(qvec=q, tvec=t, camera_id=cid, name=name.decode(),
                             xy=np.stack([rec["x"], rec["y"]], 1), p3d=rec["p3d"].copy())
        assert f.read() == b"", "trailing bytes in images.bin"
    return imgs


def read_points3D_bin(path):
    pts = {}
    with open(path, "rb") as f:
        (n,) = struct.unpack("<Q", f.read(8))
        for _ in range(n):
            pid = struct.unpack("<Q", f.read(8))[0]
            xyz = np.array(struct.unpack("<3d", f.read(24)))
            f.read(3)  # rgb
            err = struct.unpack("<d", f.read(8))[0]
            (tl,) = struct.unpack("<Q", f.read(8))
            tr = np.frombuffer(f.read(8 * tl), dtype="<u4").reshape(-1, 2)
            pts[pid] = dict(xyz=xyz, error=err, track=tr.copy())
        assert f.read() == b"", "trailing bytes in points3D.bin"
    return pts


# ----------------------------------------------------------------------------
# synthetic scene
# ----------------------------------------------------------------------------

class Scene:
    pass


def make_scene(work, rng, mode, n_images=8, n_points=1500, focal_known=True,
               outlier_frac=0.15, noise_px=0.5, disjoint=False, models=("PINHOLE", "SIMPLE_RADIAL"),
               n_extra=0):
    os.makedirs(work, exist_ok=True)
    os.makedirs(os.path.join(work, "keypoints"), exist_ok=True)
    os.makedirs(os.path.join(work, "matches"), exist_ok=True)
    os.makedirs(os.path.join(work, "images"), exist_ok=True)
    sc = Scene()
    # points in a box around the origin
    sc.X = rng.uniform([-3.0, -2.0, -3.0], [3.0, 2.0, 3.0], size=(n_points, 3))
    # cameras on an arc of radius 7 around the origin, 15 degrees apart
    image_ids = [3, 5, 8, 13, 21, 34, 55, 89][:n_images]
    camera_of = {iid: (7 if k % 2 == 0 else 2) for k, iid in enumerate(image_ids)}
    names = {iid: "seq/img_%02d.jpg" % (len(image_ids) - k) for k, iid in enumerate(image_ids)}
    sc.poses, sc.kp_point, sc.kps = {}, {}, {}
    for k, iid in enumerate(image_ids):
        ang = np.deg2rad(-52.5 + 15.0 * k)
        C = 7.0 * np.array([np.sin(ang), 0.3 * np.cos(3 * ang), -np.cos(ang)])
        R = look_at(C, np.zeros(3))
        t = -R @ C
        sc.poses[iid] = (R, t)
        if disjoint:
            # each image sees its own points, which no other image sees
            pc = np.stack([rng.uniform(-2.5, 2.5, 300), rng.uniform(-1.8, 1.8, 300),
                           rng.uniform(5.0, 9.0, 300)], 1)
            pc[:, :2] *= pc[:, 2:3] / 7.0
            uv = F * pc[:, :2] / pc[:, 2:3] + [CX, CY]
            ids = -np.ones(len(uv), int)
        else:
            pc = sc.X @ R.T + t
            uv = F * pc[:, :2] / pc[:, 2:3] + [CX, CY]
            vis = (pc[:, 2] > 0.1) & (uv[:, 0] > 1) & (uv[:, 0] < W - 1) & (uv[:, 1] > 1) & (uv[:, 1] < H - 1)
            ids = np.nonzero(vis)[0]
            uv = uv[vis]
        uv = uv + rng.normal(0, noise_px, size=uv.shape)
        # distractor keypoints that match nothing
        nd = 200
        uv = np.concatenate([uv, rng.uniform([0, 0], [W, H], size=(nd, 2))])
        ids = np.concatenate([ids, -np.ones(nd, int)])
        perm = rng.permutation(len(uv))
        sc.kps[iid] = uv[perm].astype(np.float32)
        sc.kp_point[iid] = ids[perm]
        sc.kps[iid].astype("<f4").tofile(os.path.join(work, "keypoints", "%d.bin" % iid))

    pairs = []
    for a in range(len(image_ids)):
        for b in range(a + 1, len(image_ids)):
            if b - a > 3:
                continue
            i1, i2 = image_ids[a], image_ids[b]
            if (a + b) % 5 == 0:
                i1, i2 = i2, i1  # some pairs listed with the larger id first
            p1, p2 = sc.kp_point[i1], sc.kp_point[i2]
            inv2 = {p: j for j, p in enumerate(p2) if p >= 0}
            m = [(j, inv2[p]) for j, p in enumerate(p1) if p >= 0 and p in inv2]
            m = np.array(m, dtype=np.int64).reshape(-1, 2)
            n_out = int(outlier_frac * max(len(m), 50)) if not disjoint else 150
            outl = np.stack([rng.integers(0, len(p1), n_out), rng.integers(0, len(p2), n_out)], 1)
            m = np.concatenate([m, outl])
            m = m[rng.permutation(len(m))]
            # keep at most one match per keypoint on each side (like mutual NN)
            _, u1 = np.unique(m[:, 0], return_index=True)
            m = m[np.sort(u1)]
            _, u2 = np.unique(m[:, 1], return_index=True)
            m = m[np.sort(u2)]
            fn = "matches/%d_%d.bin" % (i1, i2)
            m.astype("<u4").tofile(os.path.join(work, fn))
            pairs.append(dict(image_id1=int(i1), image_id2=int(i2), matches=fn, num_matches=int(len(m))))

    f_init = F if focal_known else 1.2 * max(W, H)
    model_params = {"SIMPLE_PINHOLE": [f_init, CX, CY], "PINHOLE": [f_init, f_init, CX, CY],
                    "SIMPLE_RADIAL": [f_init, CX, CY, 0.0], "RADIAL": [f_init, CX, CY, 0.0, 0.0],
                    "OPENCV": [f_init, f_init, CX, CY, 0.0, 0.0, 0.0, 0.0]}
    cameras = [dict(camera_id=cid, model=mdl, width=W, height=H, params=model_params[mdl],
                    has_prior_focal_length=focal_known) for cid, mdl in zip((7, 2), models)]
    # extra images that overlap nothing: random keypoints, random matches to
    # two of the scene images (they may pass verification but must not register)
    for e in range(n_extra):
        iid = 1000 + e
        image_ids.append(iid)
        camera_of[iid] = 7
        names[iid] = "extra/%d.jpg" % e
        sc.poses[iid] = (np.eye(3), np.array([0.0, 0.0, 10.0 + e]))
        sc.kps[iid] = rng.uniform([0, 0], [W, H], size=(400, 2)).astype(np.float32)
        sc.kp_point[iid] = -np.ones(400, int)
        sc.kps[iid].astype("<f4").tofile(os.path.join(work, "keypoints", "%d.bin" % iid))
        for other in image_ids[:2]:
            m = np.stack([rng.permutation(400)[:150], rng.permutation(len(sc.kps[other]))[:150]], 1)
            fn = "matches/%d_%d.bin" % (iid, other)
            m.astype("<u4").tofile(os.path.join(work, fn))
            pairs.append(dict(image_id1=int(iid), image_id2=int(other), matches=fn, num_matches=150))
    images = []
    # list images in name order, which is not id order
    for iid in sorted(image_ids, key=lambda i: names[i]):
        R, t = sc.poses[iid]
        pose = None
        if mode == "triangulate":
            pose = dict(qvec=rotmat_to_qvec(R).tolist(), tvec=t.tolist())
        images.append(dict(image_id=int(iid), name=names[iid], camera_id=camera_of[iid],
                           keypoints="keypoints/%d.bin" % iid,
                           num_keypoints=int(len(sc.kps[iid])), cam_from_world=pose))
    cfg = dict(run_id="test-%s-%s" % (mode, os.path.basename(work)), mode=mode, database_path="database.db", output_path="model",
               image_path="images", cameras=cameras, images=images, pairs=pairs,
               options=dict(min_num_matches=15, refine_focal_length=not focal_known,
                            refine_extra_params=not focal_known, max_reprojection_error=4.0,
                            num_threads=2, seed=0, min_model_size=3, multiple_models=False))
    with open(os.path.join(work, "sfm_input.json"), "w") as f:
        json.dump(cfg, f, indent=1)
    sc.disjoint = disjoint
    sc.image_ids, sc.camera_of, sc.names, sc.cfg = image_ids, camera_of, names, cfg
    return sc


# ----------------------------------------------------------------------------
# checks
# ----------------------------------------------------------------------------

FAILURES = []


def check(cond, msg):
    print(("  ok    " if cond else "  FAIL  ") + msg)
    if not cond:
        FAILURES.append(msg)


def run_script(work):
    t0 = time.time()
    p = subprocess.run([sys.executable, SCRIPT, work], capture_output=True, text=True)
    dt = time.time() - t0
    out = None
    op = os.path.join(work, "sfm_output.json")
    if os.path.exists(op):
        with open(op) as f:
            out = json.load(f)
    return p, out, dt


def check_model_ids(sc, work, out):
    model = os.path.join(work, "model")
    files = sorted(os.listdir(model))
    print("  files under output_path:", files)
    for fn in ("cameras.bin", "images.bin", "points3D.bin"):
        check(fn in files, "output has " + fn)
    cams = read_cameras_bin(os.path.join(model, "cameras.bin"))
    imgs = read_images_bin(os.path.join(model, "images.bin"))
    pts = read_points3D_bin(os.path.join(model, "points3D.bin"))
    check(set(cams) <= {2, 7} and len(cams) >= 1, "cameras.bin has the given camera ids %s" % sorted(cams))
    by_name = {v["name"]: (k, v["camera_id"]) for k, v in imgs.items()}
    ok = all(by_name.get(sc.names[i]) == (i, sc.camera_of[i]) for i in sc.image_ids if sc.names[i] in by_name)
    check(ok, "images.bin: image_id and camera_id per name are the given ones")
    # the 2D points of each image are the keypoint file, in order
    ok = all(v["xy"].shape == sc.kps[k].shape and
             np.allclose(v["xy"], sc.kps[k].astype(np.float64), atol=1e-4) for k, v in imgs.items())
    check(ok, "images.bin points2D are the given keypoints in the given order")
    # consistency between images.bin point3D ids and points3D.bin tracks
    ok = True
    for pid, p in pts.items():
        for iid, idx in p["track"]:
            if iid not in imgs or imgs[iid]["p3d"][idx] != pid:
                ok = False
    check(ok, "points3D.bin tracks agree with images.bin point3D ids")
    # tracks use the given keypoint indices: all elements of a track index
    # keypoints of the same source point
    n_pure, n_total, n_obs = 0, 0, 0
    for p in pts.values():
        src = [sc.kp_point[int(i)][int(j)] for i, j in p["track"]]
        n_obs += len(src)
        n_total += 1
        if src[0] >= 0 and all(s == src[0] for s in src):
            n_pure += 1
    purity = n_pure / max(n_total, 1)
    check(n_total > 0 and purity > 0.97,
          "track purity (tracks whose elements all index keypoints of one true point): %.4f of %d" % (purity, n_total))
    check(out["num_points3D"] == len(pts), "sfm_output num_points3D = len(points3D.bin)")
    check(out["registered_images"] == len(imgs), "sfm_output registered_images = len(images.bin)")
    return cams, imgs, pts


def test_sfm(root, rng, focal_known, models=("PINHOLE", "SIMPLE_RADIAL"), n_extra=0, mode="incremental"):
    """SfM from scratch (mode incremental, global or hierarchical), judged on the truth."""
    tag = "%s (%s focal, models %s, %d non-overlapping extra images)" % (
        mode, "known" if focal_known else "unknown", "/".join(models), n_extra)
    print("== " + tag)
    work = os.path.join(root, "%s_%s_%s_%d" % (mode, "known" if focal_known else "unknown", "_".join(models), n_extra))
    sc = make_scene(work, rng, mode, focal_known=focal_known, models=models, n_extra=n_extra)
    n_scene = len(sc.image_ids) - n_extra
    p, out, dt = run_script(work)
    print("  stderr tail:\n    " + "\n    ".join(p.stderr.strip().splitlines()[-12:]))
    check(p.returncode == 0 and out and out.get("ok"), "script succeeded (rc=%d)" % p.returncode)
    if not (out and out.get("ok")):
        print(p.stdout, p.stderr)
        return None
    print("  sfm_output:", json.dumps(out))
    print("  wall time: %.2f s" % dt)
    check(out["registered_images"] == n_scene, "all %d scene images registered (of %d)" % (n_scene, len(sc.image_ids)))
    check(out["mean_reprojection_error"] < 1.0, "mean reprojection error %.3f px < 1.0" % out["mean_reprojection_error"])
    check(out["verified_pairs"] >= len(sc.cfg["pairs"]) - 2 * n_extra,
          "verified pairs %d of %d" % (out["verified_pairs"], len(sc.cfg["pairs"])))
    cams, imgs, pts = check_model_ids(sc, work, out)
    check(all(i < 1000 for i in imgs), "images.bin holds only the registered images")
    # camera centres vs truth up to a similarity
    ids = sorted(imgs)
    C_est = np.array([-qvec_to_rotmat(imgs[i]["qvec"]).T @ imgs[i]["tvec"] for i in ids])
    C_true = np.array([-sc.poses[i][0].T @ sc.poses[i][1] for i in ids])
    s, R, t = umeyama(C_est, C_true)
    err = np.linalg.norm((s * C_est @ R.T + t) - C_true, axis=1)
    check(err.max() < 0.05, "camera centres after similarity alignment: max error %.4f (scene radius 7)" % err.max())
    # points vs truth under the same similarity
    e = []
    for pnt in pts.values():
        src = sc.kp_point[int(pnt["track"][0][0])][int(pnt["track"][0][1])]
        if src >= 0:
            e.append(np.linalg.norm(s * R @ pnt["xyz"] + t - sc.X[src]))
    check(np.median(e) < 0.02, "3D points after alignment: median error %.4f, 95%% %.4f" % (np.median(e), np.percentile(e, 95)))
    for cid, c in cams.items():
        f_est = c["params"][0]
        check(abs(f_est - F) / F < 0.01, "camera %d (%s) focal %.2f vs true %.0f" % (cid, c["model"], f_est, F))
    return out, dt, work


def test_camera_audit(root, rng):
    """The camera audit after SfM: on a good model it changes nothing; a camera moved
    2 units off (the scene's radius is 7) is found, registered again near where SfM had
    it, and no other camera is touched."""
    print("== camera audit")
    res = test_sfm(root, rng, focal_known=True)
    if res is None:
        return
    out, _, work = res
    audit = out.get("camera_audit") or {}
    check(audit.get("checked") == out["registered_images"], "audit checked every camera (%s)" % audit.get("checked"))
    check(audit.get("reregistered") == [] and audit.get("dropped") == [],
          "audit of a good model registers nothing again and drops nothing: %s" % audit)
    sys.path.insert(0, HERE)
    import colmap_sfm
    import pycolmap
    pycolmap.logging.minloglevel = 2
    inp = colmap_sfm.load_input(work)
    keypoints = {iid: colmap_sfm.read_raw(im["keypoints"], "<f4", im["num_keypoints"], "kp")
                 for iid, im in inp["images"].items()}
    rec = pycolmap.Reconstruction(os.path.join(work, "model"))
    ids = sorted(rec.reg_image_ids())
    victim = ids[len(ids) // 2]
    centres = {i: rec.images[i].projection_center().copy() for i in ids}
    frame = rec.frames[rec.images[victim].frame_id]
    pose = frame.rig_from_world
    frame.rig_from_world = pycolmap.Rigid3d(pose.rotation, pose.translation + np.array([2.0, 0.0, 0.0]))
    rec, record = colmap_sfm.audit_cameras(pycolmap, inp, rec, keypoints)
    names = [r["name"] for r in record["reregistered"]]
    check(names == [inp["images"][victim]["name"]] and record["dropped"] == [],
          "the moved camera and only it is registered again: %s" % record)
    back = np.linalg.norm(rec.images[victim].projection_center() - centres[victim]) if rec.exists_image(victim) else np.inf
    check(back < 0.01, "the moved camera is back within %.4f of where SfM had it" % back)
    others = max(np.linalg.norm(rec.images[i].projection_center() - centres[i]) for i in ids if i != victim)
    check(others < 0.01, "the other cameras moved at most %.4f" % others)


def test_triangulate(root, rng):
    print("== triangulate (true poses)")
    work = os.path.join(root, "tri")
    sc = make_scene(work, rng, "triangulate")
    p, out, dt = run_script(work)
    print("  stderr tail:\n    " + "\n    ".join(p.stderr.strip().splitlines()[-12:]))
    check(p.returncode == 0 and out and out.get("ok"), "script succeeded (rc=%d)" % p.returncode)
    if not (out and out.get("ok")):
        print(p.stdout, p.stderr)
        return None
    print("  sfm_output:", json.dumps(out))
    print("  wall time: %.2f s" % dt)
    check(out["registered_images"] == len(sc.image_ids), "all %d images in the model" % len(sc.image_ids))
    cams, imgs, pts = check_model_ids(sc, work, out)
    # poses and intrinsics unchanged
    dq = max(np.abs(imgs[i]["qvec"] * np.sign(imgs[i]["qvec"][0]) - rotmat_to_qvec(sc.poses[i][0])).max() for i in imgs)
    dt_ = max(np.abs(imgs[i]["tvec"] - sc.poses[i][1]).max() for i in imgs)
    check(dq < 1e-9 and dt_ < 1e-9, "poses kept fixed (max |dq| %.2e, max |dt| %.2e)" % (dq, dt_))
    dparams = max(np.abs(c["params"] - np.array(next(x for x in sc.cfg["cameras"] if x["camera_id"] == cid)["params"])).max()
                  for cid, c in cams.items())
    check(dparams < 1e-9, "intrinsics kept fixed (max |dparam| %.2e)" % dparams)
    e = []
    for pnt in pts.values():
        src = sc.kp_point[int(pnt["track"][0][0])][int(pnt["track"][0][1])]
        if src >= 0:
            e.append(np.linalg.norm(pnt["xyz"] - sc.X[src]))
    e = np.array(e)
    check(np.median(e) < 0.01 and np.percentile(e, 95) < 0.05 and (e > 0.1).mean() < 0.01,
          "3D points vs truth: median %.4f, 95%% %.4f, %d of %d off by more than 0.1 "
          "(scene units; points ~7 from cameras)"
          % (np.median(e), np.percentile(e, 95), int((e > 0.1).sum()), len(e)))
    n_true_multi = sum(1 for k in range(len(sc.X)) if sum(int(k in set(sc.kp_point[i])) for i in sc.image_ids) >= 2)
    check(len(pts) > 0.8 * n_true_multi, "triangulated %d of %d points seen twice or more" % (len(pts), n_true_multi))
    check(out["mean_reprojection_error"] < 1.0, "mean reprojection error %.3f px" % out["mean_reprojection_error"])
    return out, dt, work


def test_failure(root, rng):
    print("== failure (images do not overlap)")
    work = os.path.join(root, "fail")
    make_scene(work, rng, "incremental", disjoint=True)
    p, out, dt = run_script(work)
    print("  stderr tail:\n    " + "\n    ".join(p.stderr.strip().splitlines()[-6:]))
    check(p.returncode == 1, "exit code 1 (got %d)" % p.returncode)
    check(out is not None and out.get("ok") is False and isinstance(out.get("error"), str),
          "sfm_output.json has ok=false and an error: %r" % (out and out.get("error")))
    check(out is not None and out.get("run_id") == sc_run_id(work), "the output carries the input's run_id")


def test_bad_input(root):
    print("== failure (bad input: keypoint file of the wrong size)")
    work = os.path.join(root, "bad")
    make_scene(work, np.random.default_rng(5), "incremental")
    with open(os.path.join(work, "sfm_input.json")) as f:
        cfg = json.load(f)
    cfg["images"][0]["num_keypoints"] += 1
    with open(os.path.join(work, "sfm_input.json"), "w") as f:
        json.dump(cfg, f)
    # A successful result of an earlier run in the same folder must not survive.
    with open(os.path.join(work, "sfm_output.json"), "w") as f:
        json.dump({"ok": True, "run_id": "an-earlier-run", "registered_images": 9}, f)
    p, out, dt = run_script(work)
    check(p.returncode == 1 and out is not None and out.get("ok") is False,
          "exit code 1 and ok=false: %r" % (out and out.get("error")))
    check(out is not None and out.get("run_id") == cfg["run_id"], "the stale result was replaced by this run's")


def sc_run_id(work):
    with open(os.path.join(work, "sfm_input.json")) as f:
        return json.load(f)["run_id"]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--workdir", default=None)
    ap.add_argument("--keep", action="store_true")
    args = ap.parse_args()
    root = args.workdir or tempfile.mkdtemp(prefix="colmap_sfm_test_")
    os.makedirs(root, exist_ok=True)
    print("work dir:", root)
    rng = np.random.default_rng(0)
    test_sfm(root, rng, focal_known=True)
    test_sfm(root, rng, focal_known=False)
    test_sfm(root, rng, focal_known=True, models=("OPENCV", "RADIAL"), n_extra=2)
    test_sfm(root, rng, focal_known=True, models=("SIMPLE_PINHOLE", "PINHOLE"))
    for mode in ("global", "hierarchical"):
        test_sfm(root, rng, focal_known=True, mode=mode)
        test_sfm(root, rng, focal_known=False, mode=mode)
    test_camera_audit(root, rng)
    test_triangulate(root, rng)
    test_failure(root, rng)
    test_bad_input(root)
    if not args.keep and args.workdir is None:
        shutil.rmtree(root, ignore_errors=True)
    print()
    if FAILURES:
        print("%d check(s) FAILED:" % len(FAILURES))
        for m in FAILURES:
            print("  - " + m)
        return 1
    print("all checks passed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
