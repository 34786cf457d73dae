#!/usr/bin/env python3
"""A reference reconstruction by plain COLMAP SIFT through pycolmap (written for 4.2.1).

    .venv/bin/python scripts/colmap_sift_reference.py --images DIR --work WORK_DIR --out POSES_FILE [--seed S]

For a leave-one-out pseudo ground truth that shares no feature with the extractors it
judges (scripts/leave_one_out.sh --reference sift): SIFT with COLMAP's defaults at full
resolution, one camera per image with unknown intrinsics, exhaustive matching with
COLMAP's geometric verification, and COLMAP's incremental mapper; the reconstruction
with the most registered images is kept. POSES_FILE gets `name qw qx qy qz tx ty tz`
(world-to-camera, 9 decimals, qw >= 0) for every registered image; stderr says how many
of the folder's images were registered. Exit status 1 with a message on bad input or
when fewer than 3 images register.
"""

import argparse
import os
import shutil
import sys

import pycolmap

from colmap_sift_peer import format_pose

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".tif", ".tiff")


def fail(msg):
    print("colmap_sift_reference: " + msg, file=sys.stderr)
    sys.exit(1)


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--images", required=True)
    p.add_argument("--work", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    if not os.path.isdir(args.images):
        fail("%s is not a folder of images" % args.images)
    names = sorted(n for n in os.listdir(args.images) if n.lower().endswith(IMAGE_EXTENSIONS))
    if len(names) < 3:
        fail("%s holds %d images; a reconstruction needs at least 3" % (args.images, len(names)))
    pycolmap.set_random_seed(args.seed)
    shutil.rmtree(args.work, ignore_errors=True)
    os.makedirs(args.work)
    db = os.path.join(args.work, "database.db")
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = 100000  # full resolution
    pycolmap.extract_features(db, args.images, image_names=names, camera_mode=pycolmap.CameraMode.PER_IMAGE, extraction_options=extraction)
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = args.seed
    pycolmap.match_exhaustive(db, verification_options=verification)
    recs = pycolmap.incremental_mapping(db, args.images, os.path.join(args.work, "sparse"))
    if not recs:
        fail("COLMAP reconstructed nothing from %s" % args.images)
    best = max(recs.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()))
    if best.num_reg_images() < 3:
        fail("COLMAP registered only %d of %d images of %s" % (best.num_reg_images(), len(names), args.images))
    lines = []
    for image in sorted(best.images.values(), key=lambda im: im.name):
        if not image.has_pose:
            continue
        lines.append(format_pose(image.name, image.cam_from_world()))
    tmp = args.out + ".tmp"
    with open(tmp, "w") as f:
        f.write("\n".join(lines) + "\n")
    os.replace(tmp, args.out)
    print("colmap_sift_reference: %d of %d images registered, %d points" % (best.num_reg_images(), len(names), best.num_points3D()), file=sys.stderr)


if __name__ == "__main__":
    main()
