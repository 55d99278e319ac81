"""sfmap eval: association by nearest time, thresholds, filters, coarse recall."""

import csv
import json

import numpy as np
import pytest
from typer.testing import CliRunner

from sfmap_format.geodesy import enu2geodetic
from sfmap_tools.cli.app import app
from sfmap_tools.evaluate.metrics import GroundTruth, evaluate_results

runner = CliRunner()
ORIGIN = (30.5, 114.3, 20.0)


def _truth(n: int = 6) -> GroundTruth:
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = [[1, 0, 0], [0, 0, 1], [0, -1, 0]]  # camera z = north
    T[:, 0, 3] = np.arange(n) * 10.0
    return GroundTruth(np.arange(n) * 1.0 + 100.0, T)


def _rows(errors_east, statuses=None, shift_s=0.0):
    rows = []
    for i, e in enumerate(errors_east):
        status = statuses[i] if statuses else "ok"
        row = {"timestamp_ns": str(int((100.0 + i + shift_s) * 1e9)), "status": status,
               "retrieved_frame_id": "", "lat_deg": "", "lon_deg": "", "height_m": "",
               "heading_deg": "", "t_x": "", "t_y": "", "t_z": ""}
        if e is not None:
            lat, lon, h = enu2geodetic([i * 10.0 + e, 0.0, 0.0], *ORIGIN)
            row.update(lat_deg=str(lat), lon_deg=str(lon), height_m=str(h), heading_deg="0.0",
                       t_x=str(i * 10.0 + e), t_y="0", t_z="0")
        rows.append(row)
    return rows


def test_availability_rmse_and_statuses_follow_the_definitions():
    rows = _rows([0.1, 0.7, 3.0, 9.0, None, 0.2], ["ok"] * 4 + ["too_few_matches", "ok"])
    m = evaluate_results(rows, _truth(), gt_origin=ORIGIN)
    assert m["matched"] == 6 and m["with_pose"] == 5
    assert m["availability"] == {"0.5m": pytest.approx(2 / 6), "1m": pytest.approx(3 / 6),
                                 "5m": pytest.approx(4 / 6)}
    assert m["rmse_under_5m"] == pytest.approx(np.sqrt(np.mean([0.01, 0.49, 9.0, 0.04])),
                                               rel=1e-6)
    assert m["statuses"]["too_few_matches"] == pytest.approx(1 / 6)
    assert m["heading_median_deg"] == pytest.approx(0.0, abs=1e-6)
    local = evaluate_results(rows, _truth())  # no origin: map-frame positions compared
    assert local["availability"] == m["availability"]


def test_time_association_uses_a_tolerance_and_counts_the_unmatched():
    rows = _rows([0.1] * 6, shift_s=0.03)
    assert evaluate_results(rows, _truth(), gt_origin=ORIGIN)["matched"] == 6
    late = evaluate_results(rows, _truth(), gt_origin=ORIGIN, tolerance_s=0.01)
    assert late["matched"] == 0 and late["unmatched"] == 6


def test_cli_prints_a_table_per_results_file(tmp_path):
    gt = tmp_path / "gt.txt"
    T = _truth()
    gt.write_text("".join(f"{t} {x[0, 3]} 0 0 -0.7071067811865476 0 0 0.7071067811865476\n"
                          for t, x in zip(T.times_s, T.T_world_cam)))
    paths = []
    for name, errors in (("good", [0.1] * 6), ("bad", [2.0] * 6)):
        path = tmp_path / f"{name}.csv"
        rows = _rows(errors)
        with open(path, "w", newline="") as out:
            writer = csv.DictWriter(out, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
        paths.append(str(path))
    result = runner.invoke(app, ["eval", *paths, "--gt", str(gt), "--gt-origin",
                                 ",".join(map(str, ORIGIN)), "--json", "--plot",
                                 str(tmp_path / "eval.png")])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "eval.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    metrics = json.loads(result.output)
    assert metrics[paths[0]]["availability"]["0.5m"] == 1.0
    assert metrics[paths[1]]["availability"]["1m"] == 0.0
    bad = runner.invoke(app, ["eval", str(gt), "--gt", str(gt)])
    assert bad.exit_code == 1 and "not an sfmap localize results CSV" in bad.output


def test_ground_truth_from_an_importer_matched_by_image_name(tmp_path):
    """A generic-layout folder as ground truth; rows carry image names, not matching times."""
    from sfmap_tools.evaluate.metrics import read_ground_truth

    from .test_generic_synth import KNOWN_T, _layout

    source = _layout(tmp_path / "gt", datum={"lat_deg": 30.5, "lon_deg": 114.3,
                                             "height_m": 20.0})
    truth = read_ground_truth(source, "generic")
    assert truth.names == ("000.png", "001.png", "002.png")
    rows = []
    for i in range(3):
        rows.append({"image": f"{i:03d}.png", "timestamp_ns": str(10**18 + i), "status": "ok",
                     "t_x": str(KNOWN_T[0, 3] + i + 0.2), "t_y": str(KNOWN_T[1, 3]),
                     "t_z": str(KNOWN_T[2, 3]), "heading_deg": ""})
    # The offset is along world x; with z as up it is all horizontal.
    by_name = evaluate_results(rows, truth, match_by="name", up=(0, 0, 1))
    assert by_name["matched"] == 3 and by_name["median_m"] == pytest.approx(0.2)
    assert evaluate_results(rows, truth, match_by="time")["matched"] == 0  # times differ
    auto = evaluate_results(rows, truth)  # names pair more rows than times: by name
    assert auto["paired_by"] == "name" and auto["matched"] == 3


def test_seven_scenes_pose_files_as_ground_truth(tmp_path):
    """Real 7-Scenes stairs poses (frame-*.pose.txt, camera-to-world), matched by image name;
    a malformed pose file is named in the error."""
    from sfmap_tools.evaluate.metrics import read_ground_truth

    from .conftest import shared_data

    folder = shared_data("7scenes_stairs", "microsoft", "stairs", "seq-01")
    truth = read_ground_truth(folder, "7scenes")
    assert truth.names == tuple(f"frame-00000{i}.color.jpg" for i in range(3))
    np.testing.assert_allclose(truth.times_s, [0, 1 / 30, 2 / 30])
    np.testing.assert_allclose(truth.T_world_cam[0],
                               np.loadtxt(folder / "frame-000000.pose.txt"))
    rows = [{"image": name, "timestamp_ns": "0", "status": "ok", "heading_deg": "",
             "t_x": str(T[0, 3] + 0.03 * (i + 1)), "t_y": str(T[1, 3]), "t_z": str(T[2, 3])}
            for i, (name, T) in enumerate(zip(truth.names, truth.T_world_cam))]
    metrics = evaluate_results(rows, truth, match_by="name", three_d=True)
    assert metrics["matched"] == 3 and metrics["median_m"] == pytest.approx(0.06)
    broken = tmp_path / "seq"
    broken.mkdir()
    (broken / "frame-000000.pose.txt").write_text("1 0 0\n0 1 0\n")
    with pytest.raises(ValueError, match="frame-000000.pose.txt: not a 4 x 4 pose matrix"):
        read_ground_truth(broken, "7scenes")
    with pytest.raises(ValueError, match="no frame-\\*.pose.txt"):
        read_ground_truth(tmp_path, "7scenes")
