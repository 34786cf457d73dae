#!/usr/bin/env python3
"""How far each map image's own keypoints move it from its given pose.

For a map built at known poses (`mapper build --poses`), each registered image's pose is
refitted to its own triangulated keypoints and the map's points (Gauss-Newton from the
given pose, Cauchy loss of 1 px; pinhole cameras, as undistorted images have), and the table says
how far the camera's centre and rotation moved. When the points come from several
views, a pose that moves by millimetres is one its photo disagrees with by that much:
the survey's error, or the calibration's, that no localization against that ground
truth can resolve below.

With --colmap-model, the same is done for a COLMAP model of the same images (for
example the COLMAP SIFT peer's map of scripts/strecha.sh, WORK/SCENE/peer_s0/map), and
the two refits are compared image by image: when independent detectors move a camera
the same way, the disagreement is the pose's, not the detector's.

    .venv/bin/python scripts/survey_consistency.py --bundle MAP.db [--colmap-model DIR]

Used in docs/accuracy.md ("What the survey resolves").
"""
import argparse
import sqlite3
import sys

import numpy as np
import pycolmap


def rotation_from_vector(w):
    angle = np.linalg.norm(w)
    if angle < 1e-15:
        return np.eye(3)
    k = w / angle
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def pinhole(model, params, image):
    """(fx, fy, cx, cy) of a COLMAP camera without distortion; exits with a message for
    one with distortion, which this check does not model."""
    focal_and_centre = {"SIMPLE_PINHOLE": 3, "PINHOLE": 4, "SIMPLE_RADIAL": 3, "RADIAL": 3, "OPENCV": 4, "FULL_OPENCV": 4}
    if model not in focal_and_centre:
        sys.exit(f"survey_consistency: image {image} has a {model} camera; this check takes COLMAP's pinhole and radial models")
    k = focal_and_centre[model]
    if np.any(np.abs(params[k:]) > 0):
        sys.exit(f"survey_consistency: image {image}'s {model} camera has distortion {[float(v) for v in params[k:]]}; this check models a pinhole camera: use undistorted images")
    return (params[0], params[0], params[1], params[2]) if k == 3 else tuple(params[:4])


def refit(pixels, points, fx, fy, cx, cy, R0, t0, iterations=15):
    """The pose refitted to `pixels` (COLMAP convention) of `points`; returns the
    centre's move (metres, world frame), the rotation's (degrees), the median residual
    before and after (px)."""
    R, t = R0.copy(), t0.copy()

    def residuals(R, t):
        P = points @ R.T + t
        u = fx * P[:, 0] / P[:, 2] + cx
        v = fy * P[:, 1] / P[:, 2] + cy
        return P, np.stack([pixels[:, 0] - u, pixels[:, 1] - v], 1)

    _, r = residuals(R, t)
    before = np.median(np.hypot(r[:, 0], r[:, 1]))
    for _ in range(iterations):
        P, r = residuals(R, t)
        X, Y, Z = P.T
        zero, one = np.zeros_like(X), np.ones_like(X)
        # A camera-frame perturbation dP = w x P + v, (w, v) the six unknowns.
        dX = np.stack([zero, Z, -Y, one, zero, zero], 1)
        dY = np.stack([-Z, zero, X, zero, one, zero], 1)
        dZ = np.stack([Y, -X, zero, zero, zero, one], 1)
        Ju = fx * (dX / Z[:, None] - (X / Z**2)[:, None] * dZ)
        Jv = fy * (dY / Z[:, None] - (Y / Z**2)[:, None] * dZ)
        weight = 1.0 / (1.0 + (r**2).sum(1))  # Cauchy, 1 px
        J = np.concatenate([Ju, Jv])
        rr = np.concatenate([r[:, 0], r[:, 1]])
        ww = np.concatenate([weight, weight])
        step = np.linalg.solve(J.T @ (J * ww[:, None]), J.T @ (ww * rr))
        dR = rotation_from_vector(step[:3])
        R, t = dR @ R, dR @ t + step[3:]
    _, r = residuals(R, t)
    after = np.median(np.hypot(r[:, 0], r[:, 1]))
    moved = (-R.T @ t) - (-R0.T @ t0)
    angle = np.degrees(np.arccos(np.clip((np.trace(R @ R0.T) - 1) / 2, -1, 1)))
    return moved, angle, before, after, len(pixels)


def bundle_refits(path):
    db = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    points = {pid: np.array([x, y, z]) for pid, x, y, z in db.execute("SELECT point_id, x, y, z FROM points3d")}
    cameras = {cid: (model, np.frombuffer(p, dtype="<f8")) for cid, model, p in db.execute("SELECT camera_id, model, params FROM cameras")}
    out = {}
    images = db.execute("SELECT image_id, name, camera_id, qw, qx, qy, qz, tx, ty, tz FROM images WHERE registered = 1").fetchall()
    for image_id, name, camera_id, qw, qx, qy, qz, tx, ty, tz in images:
        fx, fy, cx, cy = pinhole(*cameras[camera_id], name)
        pixels, xyz = [], []
        for xy, ids in db.execute("SELECT xy, point_ids FROM keypoints WHERE image_id = ?", (image_id,)):
            xy = np.frombuffer(xy, dtype="<f4").reshape(-1, 2)
            ids = np.frombuffer(ids, dtype="<i8")
            for k in np.nonzero(ids >= 0)[0]:
                # The bundle's keypoints put the top-left pixel's centre at (0, 0); COLMAP at (0.5, 0.5).
                pixels.append(xy[k] + 0.5)
                xyz.append(points[int(ids[k])])
        if len(pixels) >= 20:
            # The bundle's quaternion is (w, x, y, z); pycolmap's Rotation3d takes (x, y, z, w).
            out[name] = refit(np.array(pixels, float), np.array(xyz), fx, fy, cx, cy, pycolmap.Rotation3d(np.array([qx, qy, qz, qw])).matrix(), np.array([tx, ty, tz]))
    return out


def colmap_refits(path):
    rec = pycolmap.Reconstruction(path)
    out = {}
    for image in rec.images.values():
        camera = rec.cameras[image.camera_id]
        fx, fy, cx, cy = pinhole(camera.model.name, np.array(camera.params), image.name)
        pose = image.cam_from_world()
        pixels, xyz = [], []
        for p in image.points2D:
            if p.has_point3D():
                pixels.append(p.xy)
                xyz.append(rec.points3D[p.point3D_id].xyz)
        if len(pixels) >= 20:
            out[image.name] = refit(np.array(pixels, float), np.array(xyz), fx, fy, cx, cy, np.array(pose.rotation.matrix()), np.array(pose.translation))
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--bundle", required=True, help="a map bundle built at known poses")
    parser.add_argument("--colmap-model", help="a COLMAP model of the same images at the same poses")
    args = parser.parse_args()
    try:
        ours = bundle_refits(args.bundle)
    except sqlite3.Error as e:
        sys.exit(f"survey_consistency: cannot read the map bundle {args.bundle}: {e}")
    peer = colmap_refits(args.colmap_model) if args.colmap_model else {}
    header = "| image | points | median residual, given / refitted px | centre moved mm | rotation moved deg |"
    if peer:
        header += " COLMAP model: centre moved mm | cosine of the two moves |"
    print(header)
    print("|" + "---|" * (header.count("|") - 1))
    cosines = []
    for name in sorted(ours):
        moved, angle, before, after, n = ours[name]
        row = f"| {name} | {n} | {before:.3f} / {after:.3f} | {1000 * np.linalg.norm(moved):.2f} | {angle:.4f} |"
        if name in peer:
            other = peer[name][0]
            cosine = moved @ other / (np.linalg.norm(moved) * np.linalg.norm(other))
            cosines.append(cosine)
            row += f" {1000 * np.linalg.norm(other):.2f} | {cosine:.2f} |"
        print(row)
    median_move = np.median([1000 * np.linalg.norm(v[0]) for v in ours.values()])
    median_angle = np.median([v[1] for v in ours.values()])
    print(f"\nmedian over {len(ours)} images: centre moved {median_move:.2f} mm, rotation {median_angle:.4f} deg")
    if peer:
        peer_move = np.median([1000 * np.linalg.norm(v[0]) for v in peer.values()])
        peer_angle = np.median([v[1] for v in peer.values()])
        print(f"COLMAP model, {len(peer)} images: centre moved {peer_move:.2f} mm, rotation {peer_angle:.4f} deg; median cosine of the two moves {np.median(cosines):.2f}")


if __name__ == "__main__":
    main()
