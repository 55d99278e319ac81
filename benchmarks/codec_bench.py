"""Image and depth codecs for map frames: bytes, decode time and what local features keep.

    python benchmarks/codec_bench.py [--every 8] [--json OUT] [--depth MAP ...]

The storage study of issue 15, image part: lossless source frames (KITTI 07 and 06 left,
1226x370 grey PNGs from ``../shared/data/kitti``; a rendered synthetic street in colour) are
resized (longest side 1226 / 640 / 512 / 384) and encoded as JPEG (the format's baseline,
Pillow, as ``sfmap_format.codecs.encode_jpeg``), WebP and AVIF (Pillow) at several
qualities. For each setting: mean kB per image, median decode ms (Pillow, one core), PSNR
against the resized lossless image, and the share of SIFT matches kept: SIFT (up to 1024)
on the lossless resized image matched to SIFT on the decoded one (mutual nearest, ratio
0.8, within 1.5 px), divided by the lossless image's keypoints. The last column is what the
localizer cares about: matches between a map frame and a query.

``--depth MAP ...``: the depth grids of those maps encoded by every lossless 16-bit codec the
dependencies have (PNG as stored and at zlib level 9, JPEG 2000 lossless and TIFF deflate from
OpenCV, each checked to decode bit for bit), mean kB per grid; the image study is skipped.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np

from sfmap_format.codecs import decode_image, encode_image

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
SIDES = (1226, 640, 512, 384)  # the synthetic street's 512x384 frames are never enlarged
SETTINGS = [("jpeg", q) for q in (40, 60, 80)] + [("webp", q) for q in (40, 60, 80)] \
    + [("avif", q) for q in (30, 50, 70)]


def sources(every: int) -> dict[str, list[np.ndarray]]:
    """Lossless frames by set name (grey KITTI; RGB synthetic)."""
    out: dict[str, list[np.ndarray]] = {}
    for name, folder in (("KITTI 07", "kitti/seq07_frames000-159/image_0"),
                         ("KITTI 06", "kitti/seq06_frames000-050_stereo/image_l")):
        files = sorted((DATA / folder).glob("*.png"))[::every]
        if files:
            out[name] = [cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) for f in files]
    return out


def synthetic(count: int) -> list[np.ndarray]:
    """Colour frames of the synthetic street (``sfmap synth`` writes them as JPEG at
    OpenCV quality 92: the nearest to lossless this set has)."""
    import tempfile

    from sfmap_tools.synth import SynthConfig, generate

    with tempfile.TemporaryDirectory() as work:
        generate(Path(work) / "scene", SynthConfig(length_m=80.0, sessions=1))
        files = sorted((Path(work) / "scene").glob("*/images/*.jpg"))
        picks = np.linspace(0, len(files) - 1, count).astype(int)
        return [cv2.cvtColor(cv2.imread(str(files[i])), cv2.COLOR_BGR2RGB) for i in picks]


#: Lossless 16-bit encoders to compare with the stored PNG: (OpenCV extension, parameters).
DEPTH_CODECS = {"PNG, zlib level 9": (".png", [cv2.IMWRITE_PNG_COMPRESSION, 9]),
                "JPEG 2000 lossless": (".jp2", [cv2.IMWRITE_JPEG2000_COMPRESSION_X1000, 1000]),
                "TIFF deflate": (".tiff", [cv2.IMWRITE_TIFF_COMPRESSION, 8])}


def depth_codecs(maps: list[Path]) -> list[dict]:
    """Mean kB per depth grid of each map, as stored and by each of ``DEPTH_CODECS``."""
    from sfmap_format import open_map

    rows = []
    for path in maps:
        sizes: dict[str, list[int]] = {"PNG as stored": []}
        with open_map(path) as sfmap:
            for i in np.flatnonzero(sfmap.frames.has_depth).tolist():
                counts = sfmap.depth(i).counts
                sizes["PNG as stored"].append(len(sfmap.depth_bytes(i)))
                for name, (extension, parameters) in DEPTH_CODECS.items():
                    ok, data = cv2.imencode(extension, counts, parameters)
                    back = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if ok else None
                    if back is None or back.dtype != counts.dtype \
                            or not np.array_equal(back, counts):
                        raise RuntimeError(f"{name} did not round-trip frame {i} of {path}")
                    sizes.setdefault(name, []).append(len(data))
        row = {"map": str(path), "grids": len(sizes["PNG as stored"]),
               **{name: float(np.mean(v)) / 1000 for name, v in sizes.items()}}
        rows.append(row)
        print(f"{path.name}: {row['grids']} grids; "
              + ", ".join(f"{name} {row[name]:.2f} kB" for name in sizes), flush=True)
    return rows


def resized(image: np.ndarray, side: int) -> np.ndarray:
    scale = side / max(image.shape[:2])
    if scale >= 1:
        return image
    size = (round(image.shape[1] * scale), round(image.shape[0] * scale))
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA)


def kept_matches(reference: np.ndarray, decoded: np.ndarray, sift: cv2.SIFT) -> float:
    grey = [cv2.cvtColor(i, cv2.COLOR_RGB2GRAY) if i.ndim == 3 else i for i in (reference, decoded)]
    (k1, d1), (k2, d2) = (sift.detectAndCompute(g, None) for g in grey)
    if d1 is None or d2 is None or len(k1) == 0:
        return 0.0
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    pairs = matcher.knnMatch(d1, d2, k=2)
    back = {m.queryIdx: m.trainIdx for m in matcher.match(d2, d1)}
    good = 0
    for pair in pairs:
        if len(pair) < 2:
            continue
        best, second = pair
        if best.distance < 0.8 * second.distance and back.get(best.trainIdx) == best.queryIdx \
                and np.hypot(*np.subtract(k1[best.queryIdx].pt, k2[best.trainIdx].pt)) < 1.5:
            good += 1
    return good / len(k1)


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    error = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float(10 * np.log10(255.0 ** 2 / max(error, 1e-12)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--every", type=int, default=8, help="every Nth KITTI frame")
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--depth", type=Path, nargs="+", default=None,
                        help="compare lossless depth codecs on these maps' grids instead")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    if args.depth:
        rows = depth_codecs(args.depth)
        if args.json:
            args.json.write_text(json.dumps(rows, indent=2) + "\n")
        return
    sets = {k: v for k, v in sources(args.every).items()}
    sets["synthetic (colour)"] = synthetic(8)
    sift = cv2.SIFT.create(nfeatures=1024)
    rows = []
    for name, images in sets.items():
        for side in SIDES:
            references = [resized(i, side) for i in images]
            for codec, quality in SETTINGS:
                sizes, times, quality_db, kept = [], [], [], []
                for reference in references:
                    data = encode_image(reference, codec, quality)
                    start = time.perf_counter()
                    decoded = decode_image(data)
                    times.append(time.perf_counter() - start)
                    if reference.ndim == 2 and decoded.ndim == 3:  # WebP has no grey mode
                        decoded = cv2.cvtColor(decoded, cv2.COLOR_RGB2GRAY)
                    sizes.append(len(data))
                    quality_db.append(psnr(reference, decoded))
                    kept.append(kept_matches(reference, decoded, sift))
                row = {"set": name, "side": int(max(references[0].shape[:2])), "codec": codec,
                       "quality": quality, "kB": float(np.mean(sizes)) / 1000,
                       "decode_ms": float(np.median(times)) * 1e3,
                       "psnr_db": float(np.mean(quality_db)),
                       "sift_kept": float(np.mean(kept))}
                rows.append(row)
                print(f"{name:20} {row['side']:5d} {codec:5} q{quality:<3d} {row['kB']:7.1f} kB "
                      f"{row['decode_ms']:6.2f} ms {row['psnr_db']:5.1f} dB "
                      f"SIFT kept {row['sift_kept']:.3f}", flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
