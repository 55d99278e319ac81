"""Availability against MB per km: stored image size, codec, quality and colour (issue 15).

    python benchmarks/storage_curve.py [--workdir out/loc-dense2] [--dims 128 32]
                                       [--grid sizes|codecs]

The localization benchmark's maps (``benchmarks/loc_bench.py``, built there or here in the same
work folder): the synthetic street (300 m, session A sparsified at Xi 0.4, session B as the
queries) and the KITTI 06 (stereo) and 07 (posed depth) samples at Xi 0.4 with their dropped
frames as queries; at other ``--xi`` values the same full maps sparsified again, queries that
became map frames left out, on a shorter grid. Each sparse map is described (dense RootSIFT
VLAD at each ``--dims``), then recoded (``sfmap recode``) at every setting of the grid and
localized by SAS(10) + FGO(10) with the full-size queries. Per setting: availability within 0.5
m, R@10m, the stored image kB per frame, the median decode ms of a stored image (one core), and
the file split into what grows with the map and what it pays once: the marginal kB per frame is
the mean of the blobs and descriptor row over all frames (image, depth, depth sigma) plus the
container's growth per frame (frame-table row, index entry) from the size difference between
the map and its first half (``sfmap subset --limit``), blobs taken out, in the zip encoding, the
fixed kB the rest (manifest,
descriptor parameters, container structure). MB per km of a 1 km map = marginal x frames per km
+ fixed, at the map's own frames per km at Xi 0.4 (also of the zip encoding, whose fixed part
is 100-150 kB smaller than HDF5's) and at the paper's spacing (9.46 m, 106 frames per km).
The rule of issue 15: at most 2.5 MB/km with availability at least 0.98 of the
full-resolution map's.
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import loc_bench

#: (longest side or None for as built, quality or None for as built, grey, codec)
GRIDS = {
    "sizes": [(None, None, False, "jpeg"), (640, 60, False, "jpeg"), (640, 40, False, "jpeg"),
              (512, 60, False, "jpeg"), (512, 40, False, "jpeg"), (384, 60, False, "jpeg"),
              (384, 40, False, "jpeg"), (384, 60, True, "jpeg"), (320, 60, False, "jpeg")],
    # JPEG's points of the sizes grid against WebP and AVIF at the same sizes (format 1.4)
    "codecs": [(None, None, False, "jpeg"), (512, 40, False, "jpeg"), (384, 60, False, "jpeg"),
               (384, 40, False, "jpeg"), (512, 60, False, "webp"), (384, 60, False, "webp"),
               (512, 50, False, "avif"), (384, 60, False, "avif"), (384, 50, False, "avif"),
               (512, 40, False, "avif"), (384, 45, False, "avif"), (384, 40, False, "avif"),
               (352, 50, False, "avif"), (320, 50, False, "avif")],
}
#: The settings measured at the other Xi values, per grid.
SHORT_GRIDS = {
    "sizes": [(None, None, False, "jpeg"), (512, 40, False, "jpeg"), (384, 60, False, "jpeg")],
    "codecs": [(None, None, False, "jpeg"), (512, 40, False, "jpeg"), (512, 40, False, "avif"),
               (384, 40, False, "avif"), (352, 50, False, "avif")],
}
#: Each case's full map and sparsify options in loc_bench's work folder.
FULL = {"synthetic": ("syn-a", {}), "KITTI 06": ("kitti06-full", {}),
        "KITTI 07": ("kitti07-full", {"denominator": "valid"})}


def cases(work: Path) -> dict[str, tuple[Path, list]]:

    out = {"synthetic": (work / "syn-sparse.sfmap.h5", loc_bench.synthetic_case(work, 300)[1])}
    for name in ("KITTI 06", "KITTI 07"):
        found = loc_bench.real_case(work, name)
        if found is not None:
            described, queries = found
            out[name] = (described.with_name(described.name.replace("-map.", "-sparse.")),
                         queries)
    return out


PAPER_FRAMES_PER_KM = 1000 / 9.46


def at_xi(work: Path, curve: Path, name: str, sparse: Path, queries: list, xi: float
          ) -> tuple[Path, list]:
    """The case's map sparsified at ``xi`` (Xi 0.4 is loc_bench's own) and the queries that
    are not frames of it (the real cases' queries are frames Xi 0.4 dropped)."""
    from sfmap_format import open_map
    from sfmap_tools.curate.merge import sparsify_map

    if xi == 0.4:
        return sparse, queries
    stem, options = FULL[name]
    target = curve / f"{sparse.stem}-xi{xi}.sfmap.h5"
    if not target.exists():
        sparsify_map(work / f"{stem}.sfmap.h5", target, xi=xi, overwrite=True, **options)
    with open_map(target) as sfmap:
        stamps = set(sfmap.frames.timestamp_ns.tolist())
    return target, [q for q in queries if q[1] not in stamps]


def decode_ms(sfmap) -> float:
    """Median milliseconds to decode one stored image (each image once)."""
    import time

    from sfmap_format.codecs import decode_image

    times = []
    for i in range(len(sfmap)):
        data = sfmap.image_bytes(i)
        started = time.perf_counter()
        decode_image(data)
        times.append(time.perf_counter() - started)
    return 1e3 * sorted(times)[len(times) // 2]


def storage(path: Path) -> dict:
    """Image kB per frame, its decode ms, marginal and fixed kB (see the module docstring),
    frames per km."""
    from sfmap_format import open_map
    from sfmap_format.convert import convert
    from sfmap_tools.curate.stats import coverage, storage_breakdown
    from sfmap_tools.query.frames import FrameQuery, subset

    with open_map(path) as sfmap:
        frames, km = len(sfmap), coverage(sfmap).road_length_m / 1000
        images = int(sfmap.frames.image_nbytes.sum())
        decode = decode_ms(sfmap)
    # blobs and descriptor rows: their mean over all frames (exact); the container's own
    # growth per frame (table rows, index entries): from the first half (sfmap subset), both
    # in the zip encoding, whose overhead grows linearly (HDF5 allocates space in steps that
    # swamp a few kB per frame on maps of a dozen frames)
    whole, half = (path.with_name(f".{path.stem}-{k}.sfmap.zip") for k in ("whole", "half"))
    convert(path, whole, overwrite=True)
    kept = subset(path, half, FrameQuery(limit=frames // 2), overwrite=True).frames_out
    sizes, blobs = [], []
    for copy in (whole, half):
        with open_map(copy) as sfmap:
            part = storage_breakdown(sfmap)
        blobs.append(part.images + part.depth + part.depth_sigma + part.descriptor_rows)
        sizes.append(copy.stat().st_size)
        copy.unlink()
    growth = (sizes[0] - sizes[1] - (blobs[0] - blobs[1])) / (frames - kept)
    marginal = blobs[0] / frames + growth
    fixed = path.stat().st_size - marginal * frames
    fixed_zip = sizes[0] - marginal * frames
    return {"frames": frames, "frames_per_km": frames / km, "image_kB": images / frames / 1e3,
            "decode_ms": decode,
            "marginal_kB": marginal / 1e3, "fixed_kB": fixed / 1e3,
            "fixed_zip_kB": fixed_zip / 1e3,
            "mb_per_km": (marginal * frames / km + fixed) / 1e6,
            "mb_per_km_zip": (marginal * frames / km + fixed_zip) / 1e6,
            "mb_per_km_paper_spacing": (marginal * PAPER_FRAMES_PER_KM + fixed) / 1e6}


def localization(path: Path, queries: list, cache: dict) -> dict:
    """SAS(10) + FGO(10) on the map (remembered by file name and size in ``cache``)."""
    key = f"{path.name}:{path.stat().st_size}"
    if key not in cache:
        row = loc_bench.evaluate(path, queries, loc_bench.METHODS["SAS(10) + FGO(10)"])
        cache[key] = {"availability_0.5m": row["availability_0.5m"],
                      "recall_10m": row["recall_10m"], "queries": row["queries_on_map"],
                      "median_ms": row["latency_ms"]["total"][0]}
    return cache[key]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--workdir", type=Path, default=Path("out/loc-dense2"))
    parser.add_argument("--dims", type=int, nargs="+", default=[128, 32])
    parser.add_argument("--xi", type=float, nargs="+", default=[0.4, 0.3])
    parser.add_argument("--grid", choices=tuple(GRIDS), default="sizes",
                        help="the settings at the first Xi: sizes, quality and colour in JPEG, "
                             "or JPEG against WebP and AVIF")
    args = parser.parse_args()
    warnings.simplefilter("ignore")
    from sfmap_tools.common.recode import RecodeOptions, recode_map
    from sfmap_tools.describe.descriptor_sets import describe_map

    curve = args.workdir / "curve"
    curve.mkdir(parents=True, exist_ok=True)
    cache_file = curve / "localization_cache.json"
    cache = json.loads(cache_file.read_text()) if cache_file.exists() else {}
    rows = []
    for name, (sparse_04, all_queries) in cases(args.workdir).items():
        for xi in args.xi:
            sparse, queries = at_xi(args.workdir, curve, name, sparse_04, all_queries, xi)
            for dim in args.dims if xi == args.xi[0] else args.dims[-1:]:
                described = curve / f"{sparse.stem}-d{dim}.sfmap.h5"
                if not described.exists():
                    describe_map(sparse, described, dim=dim, overwrite=True)
                grid = GRIDS[args.grid]
                grid = (grid if xi == args.xi[0] else SHORT_GRIDS[args.grid]) \
                    if dim == args.dims[-1] \
                    else grid[:1]
                reference = None
                for side, quality, grey, codec in grid:
                    codec_name = "" if codec == "jpeg" else f"-{codec}"
                    target = described if side is None else curve / (
                        f"{described.stem}-{side}-q{quality}{'-grey' if grey else ''}"
                        f"{codec_name}.sfmap.h5")
                    if side is not None and not target.exists():
                        recode_map(described, target, RecodeOptions(
                            max_side=side, quality=quality, grey=grey, codec=codec),
                            overwrite=True)
                    row = {"case": name, "xi": xi, "dim": dim, "side": side,
                           "quality": quality, "grey": grey, "codec": codec, **storage(target),
                           **localization(target, queries, cache)}
                    cache_file.write_text(json.dumps(cache, indent=1) + "\n")
                    reference = reference or row["availability_0.5m"]
                    row["of_full"] = row["availability_0.5m"] / reference if reference else None
                    rows.append(row)
                    print(f"{name:10} Xi {xi} d{dim:<4} {side or 'as built'!s:>8} {codec:4} "
                          f"q{quality or '-'!s:<3} {'grey' if grey else 'colour':6} image "
                          f"{row['image_kB']:5.1f} kB ({row['decode_ms']:.2f} ms), "
                          f"marginal {row['marginal_kB']:5.1f} kB/frame, "
                          f"fixed {row['fixed_kB']:5.0f} kB, "
                          f"{row['frames_per_km']:4.0f} frames/km: "
                          f"{row['mb_per_km']:5.2f} MB/km (zip {row['mb_per_km_zip']:5.2f}; "
                          f"{row['mb_per_km_paper_spacing']:4.2f} at "
                          f"9.46 m), <0.5 m {row['availability_0.5m']:.3f} ({row['of_full']:.3f} "
                          f"of full), R@10m {row['recall_10m']:.3f}, {row['queries']} queries, "
                          f"{row['median_ms']:.0f} ms", flush=True)
    stem = "storage_curve" if args.grid == "sizes" else f"storage_curve_{args.grid}"
    (curve / f"{stem}.json").write_text(json.dumps(rows, indent=2) + "\n")
    print(f"JSON: {curve / f'{stem}.json'}")
    print(f"figure: {plot(rows, curve / f'{stem}.png')}")


def plot(rows: list[dict], output: Path) -> Path:
    """Availability within 0.5 m (as a share of the full-resolution map's) against MB per km,
    at the maps' own spacing (left) and the paper's (right): every recoded setting of the last
    VLAD dim at the first Xi as a marker, a line per map and codec through its Pareto front."""
    from sfmap_tools.evaluate.plots import require_matplotlib, save_png

    plt = require_matplotlib()
    figure, axes = plt.subplots(1, 2, figsize=(12, 4.6), sharey=True)
    markers = {"jpeg": "o-", "webp": "s--", "avif": "^:"}
    for ax, key, spacing in zip(axes, ("mb_per_km", "mb_per_km_paper_spacing"),
                                ("the map's own Xi spacing", "frames 9.46 m apart")):
        colours: dict[str, str] = {}
        for case, codec in dict.fromkeys((r["case"], r.get("codec", "jpeg")) for r in rows):
            points = sorted((r[key], -r["of_full"], r["side"], r["quality"], r["grey"])
                            for r in rows if r["case"] == case
                            and r.get("codec", "jpeg") == codec
                            and r["dim"] == rows[-1]["dim"] and r["xi"] == rows[0]["xi"])
            # every setting as a marker; the line and labels on the Pareto front only (the
            # best availability for at most that many MB per km)
            front, best = [], -1.0
            for x, y, side, quality, grey in points:
                if -y > best:
                    front.append((x, -y, side, quality, grey))
                    best = -y
            colour = colours.get(case)
            ax.scatter([p[0] for p in points], [-p[1] for p in points], s=12, alpha=0.4,
                       marker=markers[codec][0], color=colour)
            line, = ax.plot([p[0] for p in front], [p[1] for p in front], markers[codec],
                            color=colour, label=f"{case} {codec}")
            colours[case] = line.get_color()
            for x, y, side, quality, grey in front:
                label = "as built" if side is None else \
                    f"{side} q{quality}{' grey' if grey else ''}"
                ax.annotate(label, (x, y), fontsize=6, xytext=(3, 3),
                            textcoords="offset points", color=line.get_color())
        ax.axhline(0.98, color="grey", lw=0.8, ls="--")
        ax.axvline(2.5, color="grey", lw=0.8, ls=":")
        ax.set_xscale("log")
        ax.set_xlabel(f"MB per km (1 km map, {spacing})")
    axes[0].set_ylabel("availability < 0.5 m, share of full resolution")
    axes[1].legend(fontsize=7)
    figure.suptitle("Stored images against localization (SAS(10) + FGO(10))")
    return save_png(figure, output, overwrite=True)


if __name__ == "__main__":
    main()
