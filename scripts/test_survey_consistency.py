#!/usr/bin/env python3
"""Checks of scripts/survey_consistency.py on synthetic cameras with known answers:
the refit finds a pose moved by a known offset, stays where the pose is right, holds
against outliers, and reads a bundle's keypoints in the bundle's pixel convention.
Exits non-zero on the first failure. Run by tests/tests/colmap_helper.rs."""
import os
import sqlite3
import sys
import tempfile

import numpy as np
import pycolmap

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import survey_consistency as sc  # noqa: E402

FX, FY, CX, CY = 1000.0, 1010.0, 640.0, 480.0


def scene(rng, n=2000):
    """Points 8-15 m in front of a camera at a rotated pose, and their exact pixels."""
    R = sc.rotation_from_vector(np.array([0.1, -0.2, 0.05]))
    t = np.array([0.3, -0.1, 0.5])
    in_camera = np.stack([rng.uniform(-6, 6, n), rng.uniform(-4, 4, n), rng.uniform(8, 15, n)], 1)
    world = (in_camera - t) @ R  # R^T (p - t), row-wise
    pixels = np.stack([FX * in_camera[:, 0] / in_camera[:, 2] + CX, FY * in_camera[:, 1] / in_camera[:, 2] + CY], 1)
    return R, t, world, pixels


def moved_pose(R, t, centre_offset, rotation):
    """The pose whose centre is `centre_offset` (m) from (R, t)'s, rotated by `rotation`."""
    centre = -R.T @ t + centre_offset
    R2 = sc.rotation_from_vector(rotation) @ R
    return R2, -R2 @ centre


def check(condition, message):
    if not condition:
        print("FAIL:", message)
        sys.exit(1)
    print("ok:", message)


def main():
    rng = np.random.default_rng(5)
    R, t, world, pixels = scene(rng)
    noisy = pixels + rng.normal(0, 0.3, pixels.shape)

    # A given pose 5 mm and 0.01 deg off: the refit moves the camera back to the truth.
    offset = np.array([0.004, -0.003, 0.0])
    R_given, t_given = moved_pose(R, t, offset, np.radians(0.01) * np.array([0.0, 0.0, 1.0]))
    moved, angle, before, after, n = sc.refit(noisy, world, FX, FY, CX, CY, R_given, t_given)
    check(n == len(pixels), f"every correspondence used ({n})")
    check(np.linalg.norm(moved + offset) < 0.0005, f"moved {1000 * moved} mm, expected {-1000 * offset}")
    check(abs(angle - 0.01) < 0.004, f"rotation moved {angle:.4f} deg, expected 0.01")
    check(after < before, f"residual {before:.3f} -> {after:.3f} px")

    # At the true pose it stays, within the noise.
    moved, angle, _, _, _ = sc.refit(noisy, world, FX, FY, CX, CY, R, t)
    check(np.linalg.norm(moved) < 0.0005 and angle < 0.003, f"at the true pose: moved {1000 * np.linalg.norm(moved):.3f} mm, {angle:.4f} deg")

    # A tenth of the correspondences 20-40 px wrong: the Cauchy loss keeps the answer.
    wrong = noisy.copy()
    k = rng.choice(len(wrong), len(wrong) // 10, replace=False)
    wrong[k] += rng.uniform(20, 40, (len(k), 2)) * rng.choice([-1, 1], (len(k), 2))
    moved, _, _, _, _ = sc.refit(wrong, world, FX, FY, CX, CY, R_given, t_given)
    check(np.linalg.norm(moved + offset) < 0.001, f"with outliers: moved {1000 * moved} mm, expected {-1000 * offset}")

    # A bundle at the true pose, keypoints in its convention (top-left pixel's centre at
    # 0, 0; COLMAP's principal point): no move. Read as COLMAP pixels, the half pixel
    # moves the camera by more than a millimetre.
    with tempfile.TemporaryDirectory() as folder:
        path = os.path.join(folder, "map.db")
        db = sqlite3.connect(path)
        db.execute("CREATE TABLE points3d (point_id INTEGER PRIMARY KEY, x REAL, y REAL, z REAL)")
        db.execute("CREATE TABLE cameras (camera_id INTEGER PRIMARY KEY, model TEXT, params BLOB)")
        db.execute("CREATE TABLE images (image_id INTEGER PRIMARY KEY, name TEXT, camera_id INTEGER, registered INTEGER, qw REAL, qx REAL, qy REAL, qz REAL, tx REAL, ty REAL, tz REAL)")
        db.execute("CREATE TABLE keypoints (image_id INTEGER, extractor_id INTEGER, xy BLOB, point_ids BLOB)")
        db.executemany("INSERT INTO points3d VALUES (?, ?, ?, ?)", [(i, *p) for i, p in enumerate(world)])
        db.execute("INSERT INTO cameras VALUES (1, 'PINHOLE', ?)", (np.array([FX, FY, CX, CY], "<f8").tobytes(),))
        x, y, z, w = pycolmap.Rotation3d(R).quat
        db.execute("INSERT INTO images VALUES (1, 'a.jpg', 1, 1, ?, ?, ?, ?, ?, ?, ?)", (w, x, y, z, *t))
        # Two extractors' rows, the second with unmatched keypoints (-1).
        half = len(pixels) // 2
        ids = np.arange(len(pixels), dtype="<i8")
        toolkit = (pixels - 0.5).astype("<f4")
        db.execute("INSERT INTO keypoints VALUES (1, 0, ?, ?)", (toolkit[:half].tobytes(), ids[:half].tobytes()))
        extra = np.concatenate([toolkit[half:], np.zeros((3, 2), "<f4")])
        extra_ids = np.concatenate([ids[half:], -np.ones(3, "<i8")])
        db.execute("INSERT INTO keypoints VALUES (1, 1, ?, ?)", (extra.tobytes(), extra_ids.tobytes()))
        db.commit()
        db.close()
        refits = sc.bundle_refits(path)
        moved, angle, before, _, n = refits["a.jpg"]
        check(n == len(pixels), f"bundle: every keypoint with a point read ({n})")
        check(before < 1e-3 and np.linalg.norm(moved) < 1e-5, f"bundle at the true pose: residual {before:.2e} px, moved {1000 * np.linalg.norm(moved):.4f} mm")
    print("all checks passed")


if __name__ == "__main__":
    main()
