"""Photo sets: a map of half of an SfM photo set's photos, localized with the other half.

    python benchmarks/photo_set_bench.py [SOURCE] [--format F] [--workdir DIR] [--max-side N]
        [--depth none|auto] [--confirming N] [--fill-views N] [--grow-rounds N]
        [--all [--against-source]] [--feature-scale S] [--sift-contrast C] [--ratio R]
        [--weak-texture N] [--match-candidates N] [--first-pose]

SOURCE is any source ``sfmap build`` reads with poses (default: the Meshroom capture of
``../shared/data/formats/meshroom_sfm``, 25 iPhone photos around a sculpture). The photos are
imported without depth (``--depth auto``: with the source's SfM points); every second one (in
time order) forms the map, which gets its depth
from its own photos only (``densify``: the plane sweep, anchored on pose-guided matches);
the others are the queries, localized with single-frame retrieval and no factor graph and
compared with the source's poses. The scene's extent is the diagonal of the box around all
camera centres, in the source's units; a query counts as right when it is ``ok`` and within
5 % of that extent. Prints the depth figures and the query table, writes
``photo_set_bench.json`` to the work folder. ``--all`` also gives every photo depth, twice:
the whole set densified as a map (``sfmap densify``) and built with ``--depth posed`` at the
same ``--max-side``. With ``--all --against-source``, both are also compared with the
source's own SfM points (COLMAP ``points3D``, OpenSfM's tracks, kapture's points3d,
nerfstudio's ``sparse_pc.ply``), each point with the cell it falls in: a reference measured
without the plane sweep (for sources whose images need no EXIF turn: the importer's points
are those of the stored pixels).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sfmap_format import Datum, open_map  # noqa: E402
from sfmap_format.convert import copy_frames, writer_like  # noqa: E402
from sfmap_tools.build import build  # noqa: E402
from sfmap_tools.depth.densify import DensifySettings, densify_map  # noqa: E402
from sfmap_tools.depth.fill import FillSettings  # noqa: E402
from sfmap_tools.describe.descriptor_sets import describe_map  # noqa: E402
from sfmap_tools.importers import IMPORTERS, detect_format  # noqa: E402
from sfmap_tools.localize import Localizer, LocalizerConfig  # noqa: E402

DEFAULT_SOURCE = (Path(__file__).resolve().parents[2] / "shared" / "data" / "formats"
                  / "meshroom_sfm" / "reconstruction")


def _valid_fraction(path: Path) -> float:
    """Mean share of valid depth cells over all frames (no depth counts as zero)."""
    with open_map(path) as sfmap:
        cells = [float(np.isfinite(sfmap.depth(i).metres).mean()) if sfmap.frames.has_depth[i]
                 else 0.0 for i in range(len(sfmap))]
    return float(np.mean(cells)) if cells else 0.0


def _against_source(dense: Path, source: Path, format: str | None) -> dict:
    """How the densified cells agree with the points the source's importer gives each frame
    (camera frame, so the map's image size does not matter): the median relative error and
    the share over 10 % of the points that fall in a valid cell."""
    dataset = IMPORTERS[format or detect_format(source)].load(source)
    errors = []
    with open_map(dense) as sfmap:
        rows = {str(f): i for i, f in enumerate(sfmap.frames.frame_id)}
        for item in dataset.frames:
            i = rows.get(item.name)
            grid = None if i is None else sfmap.depth(i)
            points = item.depth_points() if item.depth_points is not None else None
            if grid is None or points is None or not isinstance(points, np.ndarray):
                continue
            pixels, ok = grid.camera.project(points[points[:, 2] > 0])
            z = points[points[:, 2] > 0, 2]
            u, v = np.rint(pixels[ok, 0]).astype(int), np.rint(pixels[ok, 1]).astype(int)
            inside = (u >= 0) & (v >= 0) & (u < grid.camera.width) & (v < grid.camera.height)
            u, v, z = u[inside], v[inside], z[ok][inside]
            held = grid.valid[v, u]
            errors.append(np.abs(grid.metres[v[held], u[held]] - z[held]) / z[held])
    error = np.concatenate(errors) if errors else np.zeros(0)
    return {"points_compared": int(error.size),
            "median": float(np.median(error)) if error.size else None,
            "over_10pct": float(np.mean(error > 0.1)) if error.size else None}


def _rotation_error_deg(a: np.ndarray, b: np.ndarray) -> float:
    cos = (np.trace(a[:3, :3].T @ b[:3, :3]) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("source", type=Path, nargs="?", default=DEFAULT_SOURCE)
    parser.add_argument("--format", default=None)
    parser.add_argument("--workdir", type=Path, default=None)
    parser.add_argument("--max-side", type=int, default=1024,
                        help="stored image size (the map's JPEGs), longer side")
    parser.add_argument("--depth", choices=("none", "auto"), default="none",
                        help="the photos' depth before densify: none, or the source's own "
                             "(auto: its SfM points, where it has some)")
    parser.add_argument("--confirming", type=int, default=None,
                        help="neighbours that must confirm a pixel (sfmap densify --confirming; "
                             "default theirs: 1 for a photo set, else 2)")
    parser.add_argument("--fill-views", type=int, default=FillSettings().views,
                        help="neighbours that may fill empty cells (sfmap densify "
                             "--fill-views; 0: the sweep alone)")
    parser.add_argument("--grow-rounds", type=int, default=FillSettings().grow_rounds,
                        help="rounds the second pass grows the frames' cells (sfmap densify "
                             "--grow-rounds; 0: the neighbours' cells only)")
    parser.add_argument("--all", action="store_true",
                        help="also densify every photo (the whole set as the map), and "
                             "build every photo with --depth posed, and print their valid "
                             "cells")
    parser.add_argument("--against-source", action="store_true",
                        help="with --all: compare the densified cells with the source's own "
                             "SfM points")
    parser.add_argument("--feature-scale", type=float, default=LocalizerConfig.feature_scale,
                        help="sfmap localize --feature-scale")
    parser.add_argument("--sift-contrast", type=float, default=LocalizerConfig.sift_contrast,
                        help="sfmap localize --sift-contrast")
    parser.add_argument("--ratio", type=float, default=LocalizerConfig.ratio,
                        help="sfmap localize --ratio")
    parser.add_argument("--weak-texture", type=int,
                        default=LocalizerConfig.weak_texture_features,
                        help="sfmap localize --weak-texture (0: never extract again)")
    parser.add_argument("--match-candidates", type=int,
                        default=LocalizerConfig.photo_match_candidates,
                        help="map frames tried per photo (LocalizerConfig."
                             "photo_match_candidates)")
    parser.add_argument("--first-pose", action="store_true",
                        help="a photo's pose from the first map frame that gives one alone, "
                             "not from all candidates' matches pooled (photo_pool off)")
    parser.add_argument("--tolerance", type=float, default=0.05,
                        help="position error allowed, as a share of the scene's extent")
    args = parser.parse_args()
    work = args.workdir or Path(tempfile.mkdtemp(prefix="photo-set-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    photos, half = work / "photos.sfmap.h5", work / "half.sfmap.h5"
    dense, ready = work / "half-dense.sfmap.h5", work / "half-map.sfmap.h5"
    built = build(args.source, photos, format=args.format, datum=Datum.local(),
                  depth=args.depth, max_side=args.max_side, overwrite=True)
    with open_map(photos) as sfmap:
        order = np.argsort(sfmap.frames.timestamp_ns, kind="stable")
        mapped, queries = sorted(order[0::2].tolist()), order[1::2].tolist()
        with writer_like(sfmap, half, overwrite=True, keep_identity=False) as writer:
            copy_frames(sfmap, writer, mapped)
        centres = sfmap.frames.T_world_cam[:, :3, 3]
        extent = float(np.linalg.norm(centres.max(axis=0) - centres.min(axis=0)))
        truth = {int(i): sfmap.frames.T_world_cam[i] for i in queries}
        images = {int(i): sfmap.image(i) for i in queries}
    started = time.perf_counter()
    settings = DensifySettings(fill=FillSettings(views=args.fill_views,
                                                 grow_rounds=args.grow_rounds))
    if args.confirming is not None:
        settings = replace(settings, min_confirming=args.confirming, photo_set_confirming=None)
    densified = densify_map(half, dense, settings=settings, overwrite=True)
    densify_s = time.perf_counter() - started
    describe_map(dense, ready, dim=64, overwrite=True)
    rows = []
    config = LocalizerConfig(retrieval="single", fgo_window=1, feature_scale=args.feature_scale,
                             sift_contrast=args.sift_contrast, ratio=args.ratio,
                             weak_texture_features=args.weak_texture,
                             photo_match_candidates=args.match_candidates,
                             photo_pool=not args.first_pose)
    with Localizer.from_map(ready, config) as localizer:
        for k, i in enumerate(queries):
            found = localizer.localize(images[i], k)
            error = rotation = None
            if found.T_world_cam is not None:
                error = float(np.linalg.norm(found.T_world_cam[:3, 3] - truth[i][:3, 3]))
                rotation = _rotation_error_deg(found.T_world_cam, truth[i])
            rows.append({"query": int(i), "status": found.status, "inliers": found.inliers,
                         "error": error, "rotation_deg": rotation, "detail": found.detail,
                         "ms": found.timings_ms.get("total")})
    limit = args.tolerance * extent
    right = [r for r in rows if r["status"] == "ok" and r["error"] is not None
             and r["error"] <= limit]
    report = {"source": str(args.source), "format": built.format,
              "photos": built.frames_written, "map_frames": len(mapped),
              "queries": len(queries), "extent": extent, "tolerance": limit,
              "valid_depth_before": _valid_fraction(half),
              "valid_depth_after": _valid_fraction(dense),
              "frames_densified": densified.frames_densified,
              "without_depth": dict(densified.without_depth), "densify_s": densify_s,
              "ok": sum(r["status"] == "ok" for r in rows), "right": len(right),
              "rows": rows}
    print(f"{built.format}: {built.frames_written} photos, map of {len(mapped)}, "
          f"{len(queries)} queries; scene extent {extent:.3f} map units, "
          f"tolerance {limit:.3f}")
    print(f"densify: {densified.frames_densified} of {len(mapped)} frames, valid cells "
          f"{report['valid_depth_after']:.3f}, {densify_s:.1f} s, {densified.min_confirming} "
          f"confirming; without depth {report['without_depth']}")
    if args.all:  # the criterion's case: every photo of the set in the map
        started = time.perf_counter()
        whole = densify_map(photos, work / "photos-dense.sfmap.h5", settings=settings,
                            overwrite=True)
        report["all_photos"] = {"frames_densified": whole.frames_densified,
                                "valid_depth_after": _valid_fraction(work /
                                                                     "photos-dense.sfmap.h5"),
                                "densify_s": time.perf_counter() - started}
        print(f"densify of all {built.frames_written} photos: {whole.frames_densified} "
              f"frames, valid cells {report['all_photos']['valid_depth_after']:.3f}, "
              f"{whole.min_confirming} confirming")
        started = time.perf_counter()
        posed = build(args.source, work / "photos-posed.sfmap.h5", format=args.format,
                      datum=Datum.local(), depth="posed", posed_depth=settings,
                      max_side=args.max_side, overwrite=True)
        report["all_photos_posed"] = {"frames_with_depth": posed.frames_with_depth,
                                      "valid_depth_after": _valid_fraction(
                                          work / "photos-posed.sfmap.h5"),
                                      "build_s": time.perf_counter() - started}
        print(f"build --depth posed of all {posed.frames_written} photos: "
              f"{posed.frames_with_depth} frames, valid cells "
              f"{report['all_photos_posed']['valid_depth_after']:.3f}")
        if args.against_source:
            for key, name in (("all_photos", "photos-dense"), ("all_photos_posed",
                                                               "photos-posed")):
                agreement = _against_source(work / f"{name}.sfmap.h5", args.source,
                                            args.format)
                report[key]["against_source"] = agreement
                if agreement["median"] is None:
                    print("against the source's points: the source has none")
                    break
                print(f"{name} against the source's points ({agreement['points_compared']} "
                      f"in valid cells): median error {agreement['median']:.3f}, "
                      f"over 10 % {agreement['over_10pct']:.3f}")
    print(f"{'query':>5} {'status':16} {'inliers':>7} {'error':>8} {'rot deg':>7}")
    for r in rows:
        error = "-" if r["error"] is None else f"{r['error']:.3f}"
        rotation = "-" if r["rotation_deg"] is None else f"{r['rotation_deg']:.2f}"
        print(f"{r['query']:5d} {r['status']:16} {r['inliers'] or 0:7d} {error:>8} "
              f"{rotation:>7}")
    print(f"right (ok within {args.tolerance:.0%} of the extent): {len(right)} of "
          f"{len(queries)} ({len(right) / max(len(queries), 1):.0%}); ok {report['ok']}")
    times = [r["ms"] for r in rows if r["ms"] is not None]
    if times:  # the first query also reads the map frames' features
        print(f"per query: median {np.median(times):.0f} ms, max {max(times):.0f} ms")
    (work / "photo_set_bench.json").write_text(json.dumps(report, indent=2, default=str))
    print(f"written {work / 'photo_set_bench.json'}")


if __name__ == "__main__":
    main()
