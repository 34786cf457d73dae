#!/usr/bin/env python3
"""End-to-end test of scripts/colmap_sift_peer.py on a small real scene.

    .venv/bin/python scripts/test_colmap_sift_peer.py [--keep] [--workdir DIR]

Makes a scene of the first six photos of ../shared/data/strecha/fountain-P11 at a third
of their size (the cameras rescaled with them, the surveyed poses as they are), and
checks:

- a fresh run (split 3:1, seed 1) localizes both queries within 0.05 m of the survey;
- --reuse-database with the database of a run with another seed and split (3:2, seed 0)
  writes byte-identical poses to the fresh run's, without extracting again;
- a database of another scene (five of the six photos) is refused with exit status 1, a
  message that says so, and no database left in the work folder; so is the run's own.

Exit code 0 when every check passes.
"""

import argparse
import os
import shutil
import subprocess
import sys
import tempfile

import numpy as np
import pycolmap

from colmap_sift_peer import read_intrinsics, read_poses, rigid_from_pose

HERE = os.path.dirname(os.path.abspath(__file__))
SCRIPT = os.path.join(HERE, "colmap_sift_peer.py")
SOURCE = os.path.join(HERE, "..", "..", "shared", "data", "strecha", "fountain-P11")
IMAGES = 6
SHRINK = 3


def fail(msg):
    print("FAIL: " + msg, file=sys.stderr)
    sys.exit(1)


def make_scene(folder, count):
    """The first `count` photos of the source at 1/SHRINK of their size, with their
    cameras rescaled (pycolmap.Camera.rescale) and their poses as surveyed."""
    os.makedirs(os.path.join(folder, "images"))
    names = sorted(os.listdir(os.path.join(SOURCE, "images")))[:count]
    cameras = read_intrinsics(os.path.join(SOURCE, "intrinsics.txt"))
    with open(os.path.join(folder, "intrinsics.txt"), "w") as out:
        for name in names:
            bitmap = pycolmap.Bitmap.read(os.path.join(SOURCE, "images", name), True)
            w, h = bitmap.width // SHRINK, bitmap.height // SHRINK
            bitmap.rescale(w, h)  # in place
            bitmap.write(os.path.join(folder, "images", name))
            camera = cameras[name]
            camera.rescale(w, h)
            out.write("%s %s %d %d %s\n" % (name, camera.model_name, w, h, " ".join("%.6f" % v for v in camera.params)))
    poses = read_poses(os.path.join(SOURCE, "poses.txt"))
    with open(os.path.join(folder, "poses.txt"), "w") as out:
        for name in names:
            out.write(poses[name][2] + "\n")
    return names


def peer(scene, work, seed, split, *extra):
    cmd = [sys.executable, SCRIPT, "--scene", scene, "--work", work, "--seed", str(seed), "--split", split, *extra]
    return subprocess.run(cmd, capture_output=True, text=True)


def centres(path):
    """{name: camera centre} of a poses file (world-to-camera `name qw qx qy qz tx ty tz`)."""
    return {name: rigid_from_pose(pose).inverse().translation for name, pose in read_poses(path).items()}


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--keep", action="store_true", help="keep the work folder")
    p.add_argument("--workdir", help="work folder (default: a temporary one)")
    args = p.parse_args()
    if not os.path.isdir(SOURCE):
        fail("missing %s (../shared beside the checkout)" % SOURCE)
    root = args.workdir or tempfile.mkdtemp(prefix="test_colmap_sift_peer_")
    try:
        scene = os.path.join(root, "scene")
        make_scene(scene, IMAGES)

        fresh = peer(scene, os.path.join(root, "fresh"), 1, "3:1")
        if fresh.returncode != 0:
            fail("fresh run failed:\n" + fresh.stderr)
        truth = centres(os.path.join(SOURCE, "poses.txt"))
        found = centres(os.path.join(root, "fresh", "poses.txt"))
        if sorted(found) != ["0001.jpg", "0004.jpg"]:
            fail("fresh run localized %s, expected 0001.jpg and 0004.jpg" % sorted(found))
        for name, centre in found.items():
            error = np.linalg.norm(centre - truth[name])
            if error > 0.05:
                fail("%s is %.3f m from the survey" % (name, error))

        other = peer(scene, os.path.join(root, "other"), 0, "3:2")
        if other.returncode != 0:
            fail("seed 0, split 3:2 failed:\n" + other.stderr)
        source_db = os.path.join(root, "other", "database.db")
        reused = peer(scene, os.path.join(root, "reused"), 1, "3:1", "--reuse-database", source_db)
        if reused.returncode != 0:
            fail("run with --reuse-database failed:\n" + reused.stderr)
        if "reused from " + source_db not in reused.stderr or "max_image_size" in reused.stderr:
            fail("the reusing run did not say it reused the database, or extracted:\n" + reused.stderr)
        a, b = (open(os.path.join(root, d, "poses.txt")).read() for d in ("fresh", "reused"))
        if a != b:
            fail("poses differ between the fresh run and the one on a reused database:\n%s\n%s" % (a, b))

        smaller = os.path.join(root, "smaller")
        make_scene(smaller, IMAGES - 1)
        refused = peer(smaller, os.path.join(root, "refused"), 1, "3:1", "--reuse-database", source_db)
        if refused.returncode != 1 or "a database of another scene" not in refused.stderr:
            fail("a database of another scene: exit %d, stderr:\n%s" % (refused.returncode, refused.stderr))
        if os.path.exists(os.path.join(root, "refused", "database.db")):
            fail("the refused database's copy was left in the work folder")
        own = os.path.join(root, "reused", "database.db")
        itself = peer(scene, os.path.join(root, "reused"), 1, "3:1", "--reuse-database", own)
        if itself.returncode != 1 or "this run's own database" not in itself.stderr:
            fail("its own database: exit %d, stderr:\n%s" % (itself.returncode, itself.stderr))
        print("test_colmap_sift_peer: all checks passed (%s)" % root)
    finally:
        if not args.keep:
            shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
