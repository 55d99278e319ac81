"""Co-visibility, sparsify and merge: the paper's definition, policies, datums, real data."""

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from sfmap_format import (
    Camera,
    Datum,
    DescriptorSetInfo,
    Frame,
    MapWriter,
    ModelCard,
    Session,
    open_map,
    validate,
)
from sfmap_format.codecs import depth_to_counts, encode_depth_png, encode_jpeg
from sfmap_format.geodesy import ecef2enu, enu2ecef
from sfmap_format.pose import pose_parts
from sfmap_tools.cli.app import app
from sfmap_tools.curate.covis import Denominator, covisibility, grid_points, neighbour_pairs, tau
from sfmap_tools.curate.merge import MergeError, merge_maps, sparsify_map
from sfmap_tools.synth import SynthConfig, generate

runner = CliRunner()
GRID = Camera.pinhole("g", 64, 48, 40.0, 40.0, 31.5, 23.5)
IMAGE = Camera.pinhole("cam", 128, 96, 80.0, 80.0, 63.5, 47.5)
ORIGIN = (30.5, 114.3, 20.0)


def _pose(x: float = 0.0, yaw_deg: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    a = np.radians(yaw_deg)
    T[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    T[0, 3] = x
    return T


def test_tau_matches_the_geometry_of_a_plane_seen_from_a_sideways_step():
    plane = grid_points(np.full((48, 64), 10.0), GRID)
    for step in (0.0, 2.0, 5.0):
        value = tau([plane], [plane], np.linalg.inv(_pose(step))[None] @ _pose(0)[None])[0]
        # A point at column u moves by f * step / z = 4 * step cells to the left.
        expected = (64 - int(np.ceil(40 * step / 10 - 1e-9))) / 64
        assert value == pytest.approx(expected, abs=1 / 64)
    away = covisibility([plane], [plane], _pose()[None], _pose(yaw_deg=180)[None])
    assert away[0] == 0.0


def test_denominator_and_occlusion_options():
    half = np.full((48, 64), 10.0)
    half[:24] = 0.0  # top half without depth
    sparse = grid_points(half, GRID)
    T = np.eye(4)[None]
    assert tau([sparse], [sparse], T, Denominator.all)[0] == pytest.approx(0.5)
    assert tau([sparse], [sparse], T, Denominator.valid)[0] == pytest.approx(1.0)
    wall = grid_points(np.full((48, 64), 3.0), GRID)  # the target sees a nearer wall
    far = grid_points(np.full((48, 64), 10.0), GRID)
    assert tau([far], [wall], T, occlusion_tolerance=0.1)[0] == 0.0
    assert tau([far], [wall], T)[0] == 1.0


def test_batched_covisibility_equals_pair_by_pair():
    rng = np.random.default_rng(0)
    grids = [grid_points(rng.uniform(2, 40, (48, 64)), GRID) for _ in range(6)]
    poses = np.stack([_pose(rng.uniform(-5, 5), rng.uniform(-40, 40)) for _ in range(6)])
    a, b = [0, 1, 2, 3, 4], [5, 4, 3, 2, 1]
    batch = covisibility([grids[i] for i in a], [grids[j] for j in b], poses[a], poses[b])
    single = [covisibility([grids[i]], [grids[j]], poses[[i]], poses[[j]])[0]
              for i, j in zip(a, b)]
    np.testing.assert_allclose(batch, single)
    pairs = neighbour_pairs(poses, radius_m=4.0, heading_gate_deg=30)
    for i, neighbours in enumerate(pairs):
        for j in neighbours:
            assert np.linalg.norm(poses[i, :3, 3] - poses[j, :3, 3]) <= 4.0
            assert poses[i, :3, 2] @ poses[j, :3, 2] >= np.cos(np.radians(30)) - 1e-12


def _line_map(path: Path, xs, *, session: str = "s0", prefix: str = "f", origin=ORIGIN,
              t0: int = 10**18, scores=None, card_version: str = "1", depth_m: float = 15.0,
              geodetic_shift=None, without_depth: frozenset[int] = frozenset()) -> Path:
    """Frames looking forward (camera z = north) along the east axis at positions xs."""
    rng = np.random.default_rng(len(xs))
    card = ModelCard(name="desc", version=card_version, dim=8)
    with MapWriter(path, datum=Datum(origin_lat_deg=origin[0], origin_lon_deg=origin[1],
                                     origin_height_m=origin[2]),
                   cameras=[IMAGE, GRID], sessions=[Session(session_id=session)],
                   score_names=["uncertainty"] if scores is not None else ()) as writer:
        writer.add_descriptor_set(DescriptorSetInfo(name="desc", card=card))
        for i, x in enumerate(xs):
            T = np.eye(4)
            T[:3, :3] = [[1, 0, 0], [0, 0, 1], [0, -1, 0]]  # x east, y down, z north
            T[:3, 3] = [x, 0, 1.5] if geodetic_shift is None else geodetic_shift([x, 0, 1.5])
            t, q = pose_parts(T)
            row = rng.normal(size=8)
            writer.add_frame(
                Frame(frame_id=f"{prefix}{i:04d}", session_id=session, camera_id="cam",
                      timestamp_ns=t0 + i * 10**8, t_world_cam=t, q_world_cam=q,
                      depth_camera_id=None if i in without_depth else "g",
                      depth_unit_m=None if i in without_depth else 0.01,
                      scores={} if scores is None else {"uncertainty": scores[i]}),
                image=encode_jpeg(rng.integers(0, 255, (96, 128, 3), dtype=np.uint8)),
                depth=None if i in without_depth
                else encode_depth_png(depth_to_counts(np.full((48, 64), depth_m))),
                descriptors={"desc": row / np.linalg.norm(row)})
    return path


def test_sparsify_keeps_fewer_frames_as_xi_falls_and_is_deterministic(tmp_path):
    source = _line_map(tmp_path / "line.sfmap.h5", np.arange(0, 60, 0.5))
    counts = []
    for xi in (0.6, 0.5, 0.4, 0.3):
        result = sparsify_map(source, tmp_path / f"s{xi}.sfmap.h5", xi=xi)
        counts.append(result.frames_out)
        assert validate(tmp_path / f"s{xi}.sfmap.h5").valid
    assert counts == sorted(counts, reverse=True) and counts[0] > counts[-1]
    again = sparsify_map(source, tmp_path / "again.sfmap.h5", xi=0.4)
    with open_map(tmp_path / "s0.4.sfmap.h5") as a, open_map(tmp_path / "again.sfmap.h5") as b:
        assert list(a.frames.frame_id) == list(b.frames.frame_id)
        entry = a.provenance[-1]
        assert entry.operation == "sparsify" and entry.parameters["xi"] == 0.4
        assert entry.result["frames_out"] == again.frames_out
    # A plane 15 m ahead, f = 40 cells: consecutive kept frames are at most (1 - xi) of the
    # view apart, i.e. 15 m * 64/40 * 0.6 = 14.4 m at xi 0.4.
    with open_map(tmp_path / "s0.4.sfmap.h5") as m:
        spacing = np.diff(np.sort(m.frames.t_world_cam[:, 0]))
        assert spacing.max() <= 14.4 + 0.5


def test_sparsify_can_store_the_kept_images_smaller(tmp_path):
    from sfmap_format.codecs import decode_jpeg
    from sfmap_tools.common.recode import RecodeOptions

    source = _line_map(tmp_path / "line.sfmap.h5", np.arange(0, 30, 0.5))
    plain = sparsify_map(source, tmp_path / "plain.sfmap.h5", xi=0.4)
    small = tmp_path / "small.sfmap.h5"
    sparsify_map(source, small, xi=0.4, images=RecodeOptions(max_side=64, quality=50,
                                                             grey=True))
    assert validate(small).valid
    with open_map(tmp_path / "plain.sfmap.h5") as a, open_map(small) as b:
        assert list(a.frames.frame_id) == list(b.frames.frame_id)  # selection: depth only
        assert (b.cameras["cam"].width, b.cameras["cam"].height) == (64, 48)
        assert b.cameras["g"] == a.cameras["g"]  # the depth grid keeps its camera
        assert decode_jpeg(b.image_bytes(0)).shape == (48, 64)
        assert set(b.frames.image_quality.tolist()) == {50}
        assert b.depth_bytes(1) == a.depth_bytes(1)
        assert b.provenance[-1].parameters["images"]["max_side"] == 64
    with open_map(small) as b:
        assert plain.frames_out == len(b)
    result = runner.invoke(app, ["sparsify", str(source), "--for-devices", "-o",
                                 str(tmp_path / "device.sfmap.h5"), "--json"])
    assert result.exit_code == 0, result.output
    avif = runner.invoke(app, ["sparsify", str(source), "--for-devices", "--codec", "avif",
                               "-o", str(tmp_path / "avif.sfmap.h5"), "--json"])
    assert avif.exit_code == 0, avif.output
    with open_map(tmp_path / "avif.sfmap.h5") as b:
        assert b.manifest.image_codecs == ("avif",)
        assert set(b.frames.image_quality.tolist()) == {40}  # the AVIF device setting
    assert validate(tmp_path / "avif.sfmap.h5", check_blobs=True).valid
    with pytest.raises(MergeError, match="depth-unit"):
        sparsify_map(source, tmp_path / "x.sfmap.h5", images=RecodeOptions(depth_unit_m=0.05))


def test_frames_without_depth_are_kept_with_a_warning_or_dropped(tmp_path):
    # 30 frames 1 m apart; the first 8 have no depth (a car standing still: no parallax)
    source = _line_map(tmp_path / "m.sfmap.h5", np.arange(0, 30, 1.0),
                       without_depth=frozenset(range(8)))
    kept = sparsify_map(source, tmp_path / "keep.sfmap.h5", xi=0.4)
    with open_map(tmp_path / "keep.sfmap.h5") as m:
        assert int((~m.frames.has_depth).sum()) == 8  # never co-visible: all kept
    assert any(f"8 of the {kept.frames_out} kept frames have no depth" in w
               for w in kept.warnings)
    dropped = sparsify_map(source, tmp_path / "drop.sfmap.h5", xi=0.4, without_depth="drop")
    assert dropped.frames_out == kept.frames_out - 8 and not dropped.warnings
    assert dropped.sessions["s0"].discarded == kept.sessions["s0"].discarded + 8
    with open_map(tmp_path / "drop.sfmap.h5") as m:
        assert m.frames.has_depth.all()
        assert m.provenance[-1].parameters["without_depth"] == "drop"
    blind = _line_map(tmp_path / "blind.sfmap.h5", np.arange(0, 5, 1.0),
                      without_depth=frozenset(range(5)))
    with pytest.raises(MergeError, match="no input frame has depth"):
        sparsify_map(blind, tmp_path / "x.sfmap.h5", without_depth="drop")
    cli = runner.invoke(app, ["sparsify", str(source), "--without-depth", "drop", "--json",
                              "-o", str(tmp_path / "cli.sfmap.h5")])
    assert cli.exit_code == 0, cli.output
    assert json.loads(cli.stdout)["frames_out"] == dropped.frames_out
    warned = runner.invoke(app, ["sparsify", str(source), "-o", str(tmp_path / "w.sfmap.h5")])
    assert warned.exit_code == 0 and "--without-depth drop" in warned.output
    bad = runner.invoke(app, ["sparsify", str(source), "--without-depth", "maybe",
                              "-o", str(tmp_path / "b.sfmap.h5")])
    assert bad.exit_code == 2 and "keep" in bad.output


def test_freshness_replaces_the_old_session_and_incremental_does_not(tmp_path):
    old = _line_map(tmp_path / "old.sfmap.h5", np.arange(0, 40, 1.0), session="old",
                    prefix="o")
    new = _line_map(tmp_path / "new.sfmap.h5", np.arange(0.25, 40, 1.0), session="new",
                    prefix="n", t0=2 * 10**18)
    base = sparsify_map(old, tmp_path / "base.sfmap.h5", xi=0.4)
    inc = merge_maps([tmp_path / "base.sfmap.h5", new], tmp_path / "inc.sfmap.h5", xi=0.4,
                     policy="incremental")
    fresh = merge_maps([tmp_path / "base.sfmap.h5", new], tmp_path / "fresh.sfmap.h5", xi=0.4,
                       policy="freshness")
    assert inc.sessions["old"].replaced == 0 and inc.sessions["old"].kept == base.frames_out
    assert inc.sessions["new"].kept == 0  # the road is covered: nothing new to add
    assert fresh.sessions["old"].replaced == base.frames_out  # the re-driven road is renewed
    with open_map(tmp_path / "fresh.sfmap.h5") as m:
        assert set(m.frames.session_id) == {"new"}
        assert m.provenance[-1].result["sessions"]["old"]["replaced"] == base.frames_out


def test_score_policy_lower_uncertainty_wins(tmp_path):
    a = _line_map(tmp_path / "a.sfmap.h5", [0.0], prefix="a", scores=[2.0])
    b = _line_map(tmp_path / "b.sfmap.h5", [0.1], prefix="b", scores=[0.5], session="s1")
    result = merge_maps([a, b], tmp_path / "m.sfmap.h5", policy="score:uncertainty")
    assert result.sessions["s0"].replaced == 1 and result.sessions["s1"].kept == 1
    worse = merge_maps([b, a], tmp_path / "w.sfmap.h5", policy="score:uncertainty")
    assert worse.sessions["s0"].discarded == 1
    custom = merge_maps([a, b], tmp_path / "c.sfmap.h5",
                        policy=lambda frame: -frame.timestamp_ns if frame.frame_id == "a0000"
                        else float("-inf"))
    assert custom.sessions["s1"].discarded == 1


def test_merge_across_datums_is_exact_to_a_millimetre(tmp_path):
    other = (30.52, 114.34, 35.0)  # about 2 km away
    xs = np.arange(0, 100, 10.0)

    def shift(enu):  # the same physical point, expressed at the other origin
        return ecef2enu(enu2ecef(enu, *ORIGIN), *other)

    a = _line_map(tmp_path / "a.sfmap.h5", xs[:5], prefix="a")
    b = _line_map(tmp_path / "b.sfmap.zip", xs[5:], prefix="b", origin=other,
                  geodetic_shift=shift, session="s1")
    result = merge_maps([a, b], tmp_path / "m.sfmap.h5", xi=0.99)
    assert result.frames_out == 10
    with open_map(tmp_path / "m.sfmap.h5") as m:
        assert m.datum.origin == ORIGIN
        positions = m.frames.t_world_cam[np.argsort(m.frames.frame_id)]
        expected = np.column_stack([xs, np.zeros(10), np.full(10, 1.5)])
        assert np.abs(positions - expected).max() < 1e-3
        T = m.frame("b0000").T_world_cam
        assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3))


def test_descriptor_sets_kept_only_when_identical_or_refused_on_request(tmp_path):
    a = _line_map(tmp_path / "a.sfmap.h5", [0.0, 30.0], prefix="a")
    b = _line_map(tmp_path / "b.sfmap.h5", [60.0], prefix="b", card_version="2", session="s1")
    result = merge_maps([a, b], tmp_path / "m.sfmap.h5")
    assert result.descriptor_sets == [] and "not the same in every input" in result.warnings[0]
    with pytest.raises(MergeError, match="required descriptor set 'desc' is made by different"):
        merge_maps([a, b], tmp_path / "r.sfmap.h5", require_descriptors=["desc"])
    assert not (tmp_path / "r.sfmap.h5").exists()
    same = _line_map(tmp_path / "c.sfmap.h5", [60.0], prefix="c", session="s1")
    kept = merge_maps([a, same], tmp_path / "k.sfmap.h5", require_descriptors=["desc"])
    assert kept.descriptor_sets == ["desc"]
    with open_map(tmp_path / "k.sfmap.h5") as m, open_map(same) as c:
        np.testing.assert_array_equal(m.descriptors("desc")[-1], c.descriptors("desc")[0])


def test_merge_cli_reports_counts_and_refuses_clashes(tmp_path):
    a = _line_map(tmp_path / "a.sfmap.h5", np.arange(0, 20, 1.0), prefix="a")
    b = _line_map(tmp_path / "b.sfmap.h5", np.arange(10, 40, 1.0), prefix="b", session="s1",
                  t0=2 * 10**18)
    out = tmp_path / "m.sfmap.h5"
    result = runner.invoke(app, ["merge", str(a), str(b), "-o", str(out), "--policy",
                                 "freshness", "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.output)
    assert report["frames_in"] == 50 and report["frames_out"] < 50
    assert set(report["sessions"]) == {"s0", "s1"}
    assert report["mb_per_km_after"] < report["mb_per_km_before"]
    assert runner.invoke(app, ["merge", str(a), str(b), "-o", str(out)]).exit_code == 2
    # The same map twice (or a session already in a city map) is the same frames: kept once.
    twice = runner.invoke(app, ["merge", str(a), str(a), "-o", str(tmp_path / "x.sfmap.h5"),
                                "--json"])
    assert twice.exit_code == 0, twice.output
    again = json.loads(twice.stdout)
    once = json.loads(runner.invoke(app, ["sparsify", str(a), "-o",
                                          str(tmp_path / "s.sfmap.h5"), "--json"]).stdout)
    assert again["frames_repeated"] == 20 and again["frames_out"] == once["frames_out"]
    with open_map(tmp_path / "x.sfmap.h5") as x, open_map(tmp_path / "s.sfmap.h5") as y:
        assert list(x.frames.frame_id) == list(y.frames.frame_id)
    moved = _line_map(tmp_path / "moved.sfmap.h5", np.arange(0, 20, 1.0) + 0.5, prefix="a")
    clash = runner.invoke(app, ["merge", str(a), str(moved), "-o", str(tmp_path / "z.sfmap.h5")])
    assert clash.exit_code == 1 and "different content" in clash.output
    assert "a.sfmap.h5" in clash.output and "moved.sfmap.h5" in clash.output
    bad = runner.invoke(app, ["sparsify", str(a), "-o", str(tmp_path / "y.sfmap.h5"),
                              "--policy", "newest"])
    assert bad.exit_code == 2 and "unknown policy" in bad.output


def test_synthetic_two_sessions_freshness_renews_the_overlap(tmp_path):
    config = SynthConfig(length_m=60, sessions=2, width=160, height=120, rate_hz=2.0, seed=5,
                         overlap_shift=0.5)
    generate(tmp_path / "scene", config)
    maps = []
    for name in ("session-a", "session-b"):
        out = tmp_path / f"{name}.sfmap.h5"
        assert runner.invoke(app, ["build", str(tmp_path / "scene" / name), "-o", str(out),
                                   "--georef-origin", "30.5283,114.3556,30",
                                   "--georef"]).exit_code == 0
        maps.append(out)
    inc = merge_maps(maps, tmp_path / "inc.sfmap.h5", policy="incremental")
    fresh = merge_maps(maps, tmp_path / "fresh.sfmap.h5", policy="freshness")
    assert inc.sessions["session-a"].replaced == 0
    assert fresh.sessions["session-a"].replaced > 0
    assert fresh.sessions["session-b"].kept > inc.sessions["session-b"].kept
