"""Write the SF-Loc fixtures with real torch tensors (run once; needs torch, which the test
suite does not): ``python tests/data/sfloc/make_fixtures.py``.

Layouts follow the reference pipeline: ``map/sf_map.pkl`` as its generate_sf_map step writes
it (plain ``pickle.dump``; poses concatenated into one flat array, images and depth as arrays of
encoded bytes, descriptors from a torch model as a tensor), and ``video/`` with
``poses_post.txt`` + ``depth_video.pkl`` (dicts of torch tensors). Known camera poses, depth
and the datum go to ``expected.json`` so the tests check the importer against the truth.
"""

import json
import pickle
from pathlib import Path

import cv2
import numpy as np
import torch
from scipy.spatial.transform import Rotation

HERE = Path(__file__).resolve().parent
W, H, N = 64, 48, 4
CALIB = [50.0, 51.0, 31.5, 23.5, 0.0, 0.0, 0.0, 0.0]
I_T_C = np.eye(4)
I_T_C[:3, :3] = Rotation.from_euler("xyz", [-90, 0, -90], degrees=True).as_matrix()
I_T_C[:3, 3] = [0.15, 0.7, 0.2]
ECEF_REF = [-2267749.0, 5009154.0, 3221290.0]  # near Wuhan


def main() -> None:
    rng = np.random.default_rng(0)
    T_world_cam, depth_m, images, pngs, rows, disps, stamps = [], [], [], [], [], {}, {}
    for i in range(N):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("z", 10 * i, degrees=True).as_matrix() @ I_T_C[:3, :3]
        T[:3, 3] = [3.0 * i, 1.0, 0.5]
        T_imu = T @ np.linalg.inv(I_T_C)
        q = Rotation.from_matrix(T_imu[:3, :3]).as_quat()  # x y z w
        rows.append(np.r_[T_imu[:3, 3], q])
        depth = np.full((H // 8, W // 8), 5.0 + i)
        depth[0, 0] = 0.0  # invalid cell
        image = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
        images.append(np.frombuffer(cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 60])[1]
                                    .tobytes(), np.uint8))
        pngs.append(np.frombuffer(cv2.imencode(".png", np.round(depth * 100).astype(np.uint16))[1]
                                  .tobytes(), np.uint8))
        disps[i * 3] = torch.tensor(np.where(depth > 0, 1 / np.maximum(depth, 1e-9), 0.0),
                                    dtype=torch.float32)
        stamps[i * 3] = torch.tensor(1000.0 + i * 0.5, dtype=torch.float64)
        T_world_cam.append(T.tolist())
        depth_m.append(5.0 + i)
    descriptors = torch.nn.functional.normalize(torch.randn(N, 16), dim=1)
    sf_map = {"descriptor": descriptors, "image": images, "disps": pngs,
              "poses": np.concatenate(rows), "xyz_ref": torch.tensor(ECEF_REF, dtype=torch.float64),
              "tstamps": [1000.0 + i * 0.5 for i in range(N)], "calib": np.array(CALIB),
              "vpr_model": {"method": "eigenplaces", "backbone": "ResNet50",
                            "descriptors_dimension": 16, "image_size": [384, 512]}}
    (HERE / "map").mkdir(exist_ok=True)
    with open(HERE / "map" / "sf_map.pkl", "wb") as out:
        pickle.dump(sf_map, out)
    video = HERE / "video"
    (video / "images").mkdir(parents=True, exist_ok=True)
    with open(video / "depth_video.pkl", "wb") as out:
        pickle.dump({"disps": disps, "stamps": stamps, "Tic": I_T_C}, out)
    lines = [f"{1000.0 + i * 0.5:.6f} " + " ".join(f"{v:.12f}" for v in rows[i]) for i in range(N)]
    (video / "poses_post.txt").write_text("\n".join(lines) + "\n")
    for i in range(N):
        cv2.imwrite(str(video / "images" / f"{1000.0 + i * 0.5:.6f}.png"),
                    cv2.imdecode(images[i], cv2.IMREAD_COLOR))
    (video / "calib.txt").write_text(" ".join(map(str, CALIB)) + "\n")
    yaml = ("%YAML:1.0\ni_T_c: !!opencv-matrix\n   rows: 4\n   cols: 4\n   dt: d\n   data: ["
            + ", ".join(f"{v:.12f}" for v in I_T_C.ravel()) + "]\n")
    (HERE / "map" / "calib.yaml").write_text(yaml)
    torch.save({"disps": disps, "stamps": stamps}, HERE / "torch_save.pt")
    (HERE / "expected.json").write_text(json.dumps(
        {"T_world_cam": T_world_cam, "depth_m": depth_m, "ecef_ref": ECEF_REF,
         "descriptors": descriptors.numpy().tolist()}, indent=1))


if __name__ == "__main__":
    main()
