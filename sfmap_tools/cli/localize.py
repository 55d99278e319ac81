"""``sfmap localize``: localize a folder of query images against a map."""

from __future__ import annotations

import csv
import io
import warnings as warnings_module
from pathlib import Path
from typing import Annotated, Any

import typer

from .common import (
    EXIT_FAILURE,
    EXIT_USAGE,
    csv_cell,
    echo,
    fail,
    parse_triple,
    print_json,
    progress_bar,
    refuse_output,
    strict_json,
)
from .options import FEATURE_SCALE, JSON, RATIO, SIFT_CONTRAST, WEAK_TEXTURE


def query_images(folder: Path) -> tuple[list[tuple[float, Path]], list[str]]:
    """(time in seconds, path) of the query images, in time order, and warnings.

    Times come from ``images.txt`` (``timestamp_s relative/path`` lines) in the folder or its
    parent, else KITTI-style numbered frames (``times.txt``, else 10 Hz), else file names that
    are numbers (seconds), else the name order at 10 Hz (the rule of
    :func:`sfmap_tools.common.textio.timed_images`, with a warning where it guesses).
    """
    from sfmap_tools.common.textio import image_files, timed_images

    rows, warnings = timed_images(folder, [folder / "images.txt",
                                           folder.parent / "images.txt"])
    if rows is not None:
        return rows, warnings
    images = image_files(folder)
    warning = (f"{folder}: image names are not times and there is no images.txt; queries are "
               "timed by name order at 10 Hz")
    return [(0.1 * i, p) for i, p in enumerate(images)], [warning]


def localize_command(
    map_path: Annotated[str, typer.Argument(metavar="MAP", help="Map with depth and a "
                                                              "descriptor set, or an ENU "
                                                              "tile set of such maps (a file, "
                                                              "an http(s):// URL or s3://, "
                                                              "gs://, az://).")],
    images: Annotated[Path, typer.Option(help="Folder of query images; their times: see "
                                              "'Query times' below.")],
    output: Annotated[Path, typer.Option("-o", "--output", help="results.csv to write.")],
    odometry: Annotated[Path | None, typer.Option(help="Query odometry, TUM rows (t x y z qx qy "
                                                       "qz qw) in any local frame; only "
                                                       "relative motion is used.")] = None,
    camera: Annotated[Path | None, typer.Option(help="Query camera (JSON or OpenCV YAML); "
                                                     "default: the map's camera.")] = None,
    retrieval: Annotated[str, typer.Option(help="sas (needs odometry), single or naive.")]
    = "sas",
    fgo: Annotated[int, typer.Option(help="Factor-graph window (frames; 1 disables).", min=1)]
    = 10,
    tolerance: Annotated[float, typer.Option(help="Odometry association tolerance, s.")] = 0.02,
    matcher: Annotated[str | None, typer.Option(help="A registered learned matcher for the "
                                                     "features, e.g. lighterglue with xfeat "
                                                     "(sfmap models export lighterglue); "
                                                     "default: mutual nearest neighbours.")]
    = None,
    max_features: Annotated[int, typer.Option(help="Local features matched per image (SIFT: "
                                                   "detected; a model: its strongest).",
                                              min=16)] = 2048,
    feature_side: Annotated[int, typer.Option(help="Extract local features with the image's "
                                                   "longer side at most this many pixels "
                                                   "(0: no cap; 720 runs KITTI frames at "
                                                   "10 Hz on two cores).", min=0)] = 720,
    feature_scale: FEATURE_SCALE = 0.75,
    sift_contrast: SIFT_CONTRAST = 0.04,
    ratio: RATIO = 0.8,
    weak_texture: WEAK_TEXTURE = 512,
    descriptor_set: Annotated[str | None, typer.Option(help="Descriptor set to retrieve with "
                                                            "(default: the map's only one).")]
    = None,
    features: Annotated[str, typer.Option(help="Local features: sift (no model) or a "
                                               "registered local-features model, e.g. xfeat "
                                               "(sfmap models export xfeat).")] = "sift",
    geojson: Annotated[Path | None, typer.Option(help="Also write the poses as GeoJSON.")]
    = None,
    prior: Annotated[str | None, typer.Option(help="Tile sets: LAT,LON,RADIUS_M of the first "
                                                   "query (a GNSS fix, radius up to 100 km); "
                                                   "without it the first query is placed by a "
                                                   "coarse index of the tiles (sets of up to "
                                                   "256 tiles).")] = None,
    cache: Annotated[Path | None, typer.Option(help="Remote tile sets: folder of downloaded "
                                                    "tiles (default $SFMAP_CACHE, else "
                                                    "~/.cache/sfmap/tiles).")] = None,
    overwrite: Annotated[bool, typer.Option(help="Replace outputs that exist.")] = False,
    json_output: JSON = False,
) -> None:
    """Localize query images: retrieval (SAS over the query history with odometry), local
    feature matching against the retrieved map frame, PnP and a multi-frame factor graph. Writes one
    CSV row per query: time, image, status, pose, lat/lon/height, retrieved frame, timings.
    Query times: images.txt ('timestamp_s path') in or beside the images folder; else
    KITTI-style numbered frames (000042.png) timed by times.txt there, or at 10 Hz with a
    warning; else file names that are numbers (seconds); else name order at 10 Hz.

    Query photos are read as displayed (their EXIF orientation applied); one of the map
    camera's shape turned a quarter (a phone held the other way) is turned back by its tag,
    localized, and its pose rolled with it (the row's detail says so).

    A tile set (sfmap tile) is opened tile by tile: the tiles within the halo + 50 m of the
    position (--prior for the first query, then the last fix carried by odometry), so memory
    and downloads do not grow with the city.

    Example: sfmap localize city.sfmap.h5 --images drive2/images --odometry drive2/vio.txt
    -o results.csv (or --features xfeat --descriptor-set vlad-xfeat after sfmap models export
    xfeat and sfmap describe --local xfeat)

    Example: sfmap localize city.sfmap-tiles.json --images drive2/images --odometry
    drive2/vio.txt --prior 48.137,11.575,50 -o results.csv (or
    https://maps.example.org/city.sfmap-tiles.json: the tiles needed are downloaded into
    --cache, verified by their SHA-256)
    """
    import cv2
    import numpy as np

    from sfmap_format.pose import pose_matrix, quat_xyzw_to_wxyz
    from sfmap_format.tiles import is_tileset_path
    from sfmap_format.writer import write_atomically
    from sfmap_tools.common.imageio import exif_orientation, read_image
    from sfmap_tools.common.textio import read_numeric
    from sfmap_tools.common.timeconv import seconds_to_ns
    from sfmap_tools.importers.calibration import read_camera_file
    from sfmap_tools.importers.tum import associate
    from sfmap_tools.localize import (
        LocalizerConfig,
        LocalizerWarning,
        open_localizer,
    )

    for path in (output, geojson):
        refuse_output(path, overwrite)
    if not images.is_dir():
        raise fail(f"{images}: image folder not found", EXIT_USAGE)
    if retrieval not in ("sas", "single", "naive"):
        raise fail("--retrieval must be sas, single or naive", EXIT_USAGE)
    tileset = is_tileset_path(map_path)
    if not map_path.lower().startswith(("http://", "https://")) and not Path(map_path).exists():
        raise fail(f"{map_path}: no such map or tile set", EXIT_USAGE)
    first_prior = None
    if prior is not None:
        if not tileset:
            raise fail("--prior applies to tile sets (*.sfmap-tiles.json); a map file is "
                       "searched whole", EXIT_USAGE)
        first_prior = parse_triple(prior, "--prior", "LAT,LON,RADIUS_M")
    queries, warnings = query_images(images)
    if not queries:
        raise fail(f"{images}: no JPEG or PNG images", EXIT_USAGE)
    poses = [None] * len(queries)
    query_camera = read_camera_file(camera) if camera is not None else None
    if odometry is not None:
        table = read_numeric(odometry, 8)
        index = associate(np.array([t for t, _ in queries]), table[:, 0], tolerance)
        poses = [None if j < 0 else pose_matrix(table[j, 1:4], quat_xyzw_to_wxyz(
            table[j, 4:8] / np.linalg.norm(table[j, 4:8]))) for j in index]
        missing = sum(p is None for p in poses)
        if missing:
            warnings.append(f"{odometry}: no odometry within {tolerance} s for {missing} "
                            "queries; they use single-frame retrieval")
    with warnings_module.catch_warnings(record=True) as caught:
        warnings_module.simplefilter("always", LocalizerWarning)
        config = LocalizerConfig(retrieval=retrieval, fgo_window=fgo, features=features,
                                 descriptor_set=descriptor_set, max_features=max_features,
                                 matcher=matcher, feature_max_side=feature_side or None,
                                 feature_scale=feature_scale, sift_contrast=sift_contrast,
                                 ratio=ratio, weak_texture_features=weak_texture)
        localizer = open_localizer(map_path, config,
                                   **({"cache_dir": cache} if tileset else {}))
    warnings.extend(str(w.message) for w in caught)
    # the unit of t_x, t_y, t_z, for sfmap eval: a tile set is ENU, so metric
    scale = "metric" if tileset or localizer.map.datum.is_metric else "unknown"
    rows: list[dict[str, Any]] = []
    points: list[dict[str, Any]] = []  # GeoJSON features of the fixes
    with localizer, progress_bar("localizing", len(queries), enabled=not json_output) as step, \
            warnings_module.catch_warnings(record=True) as caught:
        warnings_module.simplefilter("always", LocalizerWarning)
        for (seconds, path), pose in zip(queries, poses):
            stamp = seconds_to_ns(seconds, f"{path.name}: query time")
            image, reason = read_image(path, cv2.IMREAD_COLOR, localizer.config.max_pixels)
            if image is None:
                rows.append({"image": path.name, "timestamp_ns": stamp, "status": "bad_image",
                             "detail": reason})
                step(1)
                continue
            rgb = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
            result = localizer.localize(rgb, stamp, pose, query_camera,
                                        orientation=exif_orientation(path), prior=first_prior)
            first_prior = None  # the first query's: later ones follow the fixes
            rows.append({"image": path.name, **result.to_row(), "scale": scale})
            if result.lat_deg is not None:
                points.append({"type": "Feature", "geometry": {
                    "type": "Point", "coordinates": [result.lon_deg, result.lat_deg,
                                                     result.height_m]},
                    "properties": {"image": path.name, "status": result.status,
                                   "heading_deg": result.heading_deg,
                                   "retrieved_frame_id": result.retrieved_frame_id}})
            step(1)
    warnings.extend(dict.fromkeys(str(w.message) for w in caught))
    columns = list(dict.fromkeys(key for row in rows for key in row))
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=columns, restval="")
    writer.writeheader()
    writer.writerows({k: csv_cell(v) for k, v in row.items()} for row in rows)
    write_atomically(output, buffer.getvalue().encode(), overwrite=overwrite)
    if geojson is not None:
        write_atomically(geojson, strict_json({"type": "FeatureCollection",
                                               "features": points}).encode(),
                         overwrite=overwrite)
    counts: dict[str, int] = {}
    for row in rows:
        counts[row["status"]] = counts.get(row["status"], 0) + 1
    totals = [row["ms_total"] for row in rows if row.get("ms_total") is not None]
    summary = {"output": str(output), "queries": len(rows), "statuses": counts,
               **({"tiles_downloaded_bytes": localizer.bytes_downloaded}  # type: ignore[attr-defined]
                  if tileset else {}),
               "details": list(dict.fromkeys(r["detail"] for r in rows if r.get("detail"))),
               "median_ms": float(np.median(totals)) if totals else None, "warnings": warnings}
    localized = counts.get("ok", 0) + counts.get("propagated", 0)
    if json_output:
        print_json(summary)
    else:
        for warning in warnings:
            echo(f"warning: {warning}", err=True)
        echo(f"{output}: {len(rows)} queries, " + ", ".join(f"{k} {v}"
                                                                 for k, v in counts.items())
                   + (f"; median {summary['median_ms']:.0f} ms per query" if totals else ""))
    if localized == 0:
        details = list(dict.fromkeys(row["detail"] for row in rows if row.get("detail")))
        raise fail(f"none of the {len(rows)} queries was localized ("
                   + ", ".join(f"{k} {v}" for k, v in counts.items()) + ")"
                   + (f": {'; '.join(details[:3])}" if details else "")
                   + f"; the rows are in {output}", EXIT_FAILURE)


def register(app: typer.Typer) -> None:
    app.command("localize")(localize_command)
