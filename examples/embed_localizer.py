"""Embedding the sfmap localizer in an application: the whole API in one short program.

    python examples/embed_localizer.py MAP IMAGES_DIR [ODOMETRY_TUM]

MAP needs depth and a descriptor set (``sfmap describe MAP -o MAP2`` adds one). IMAGES_DIR
holds the query images, named by their time in seconds or listed in an ``images.txt``
(``timestamp_s path``). ODOMETRY_TUM (optional) has one ``t x y z qx qy qz qw`` row per query
in any local frame (VIO, wheel odometry); only relative motion is used. Nothing here needs
torch or a GPU. With XFeat exported (``sfmap models export xfeat``) and a map described with
``--local xfeat``, pass ``LocalizerConfig(features="xfeat")`` to match XFeat features instead
of SIFT.
"""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np

from sfmap_format.pose import pose_matrix, quat_xyzw_to_wxyz
from sfmap_tools.cli.localize import query_images
from sfmap_tools.localize import Localizer, LocalizerConfig


def main(map_path: str, images: str, odometry_path: str | None = None) -> None:
    odometry = np.loadtxt(odometry_path) if odometry_path else None
    config = LocalizerConfig(retrieval="sas" if odometry is not None else "single")
    with Localizer.from_map(map_path, config) as localizer:
        for k, (seconds, path) in enumerate(query_images(Path(images))[0]):
            image = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
            pose = None
            if odometry is not None:
                row = odometry[np.argmin(np.abs(odometry[:, 0] - seconds))]
                pose = pose_matrix(row[1:4], quat_xyzw_to_wxyz(row[4:8]))
            result = localizer.localize(image, int(seconds * 1e9), pose)
            if result.status in ("ok", "propagated"):
                where = (f"lat {result.lat_deg:.7f} lon {result.lon_deg:.7f} heading "
                         f"{result.heading_deg:.1f} deg" if result.lat_deg is not None
                         else f"map frame position {np.round(result.T_world_cam[:3, 3], 2)}")
                print(f"{path.name}: {result.status} {where}, {result.inliers} inliers, "
                      f"{result.timings_ms['total']:.0f} ms")
            else:  # a status, never a made-up pose
                print(f"{path.name}: {result.status}")
            if k == 0:
                print(f"  (matched against map frame {result.retrieved_frame_id})")


if __name__ == "__main__":
    if len(sys.argv) not in (3, 4):
        sys.exit(__doc__)
    main(*sys.argv[1:])
