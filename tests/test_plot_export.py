"""sfmap plot and sfmap export --geojson."""

import json

import numpy as np
from typer.testing import CliRunner

from sfmap_format import Datum, open_map
from sfmap_format.geodesy import enu2geodetic
from sfmap_tools.cli.app import app

from .conftest import write_test_map

runner = CliRunner()


def test_plot_writes_a_png_with_one_panel_per_map(tmp_path):
    a = write_test_map(tmp_path / "a.sfmap.h5")
    b = write_test_map(tmp_path / "b.sfmap.zip", frames=5, seed=1)
    out = tmp_path / "maps.png"
    result = runner.invoke(app, ["plot", str(a), "--compare", str(b), "-o", str(out)])
    assert result.exit_code == 0, result.output
    import cv2
    image = cv2.imread(str(out))
    assert image is not None and image.shape[1] > 1.8 * image.shape[0]  # two panels wide
    again = runner.invoke(app, ["plot", str(a), "-o", str(out)])
    assert again.exit_code == 2 and "overwrite" in again.output
    geo = runner.invoke(app, ["plot", str(a), "-o", str(tmp_path / "geo.png"), "--geographic"])
    assert geo.exit_code == 0


def test_geojson_has_one_point_per_frame_at_its_geodetic_position(tmp_path):
    path = write_test_map(tmp_path / "a.sfmap.h5")
    out = tmp_path / "frames.geojson"
    result = runner.invoke(app, ["export", str(path), "--geojson", str(out)])
    assert result.exit_code == 0, result.output
    collection = json.loads(out.read_text())
    with open_map(path) as m:
        lat, lon, h = enu2geodetic(m.frames.t_world_cam, *m.datum.origin)
        assert len(collection["features"]) == len(m)
        coords = np.array([f["geometry"]["coordinates"] for f in collection["features"]])
        np.testing.assert_allclose(coords[:, 0], lon, atol=1e-8)
        np.testing.assert_allclose(coords[:, 1], lat, atol=1e-8)
        first = collection["features"][0]["properties"]
        assert first["frame_id"] == str(m.frames.frame_id[0])
        assert first["score_freshness"] == 0.0
        # frames look along camera z = world z (up) in this map; the heading is still defined
        assert 0.0 <= first["heading_deg"] < 360.0
    local = write_test_map(tmp_path / "l.sfmap.h5", datum=Datum.local())
    refused = runner.invoke(app, ["export", str(local), "--geojson", str(tmp_path / "l.json")])
    assert refused.exit_code == 1 and "local" in refused.output
    assert not (tmp_path / "l.json").exists()
