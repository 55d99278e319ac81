"""Place retrieval across seasons (GRIEF) and sessions (synthetic street), side by side.

    python benchmarks/retrieval_bench.py [--rerank 10] [--workdir out/retrieval]

Data: ``../shared/data/seasons_grief`` (Michigan and Stromovka, 5 places each, 12 monthly
sessions): database = one session's 10 places, queries = the same places in another session,
all 132 ordered session pairs. Two fitting protocols for the VLAD models: ``all`` (codebook and
whitening fitted on all 120 images, as issue 14's table) and ``database`` (fitted on the
database session alone: what a map of 10 frames would hold). Prints R@1 / R@5 per descriptor,
descriptor bytes per frame (float16 rows), ms per image (local features + VLAD + projection),
and verification re-ranking (SIFT matches, RANSAC fundamental-matrix inliers) of the top 3 and
``--rerank`` of the keypoint VLAD and of the dense default, with ms per verified pair. Then the
synthetic two-session street (session A's frames as the database, session B's as a query
stream without odometry): single images against sequence scores of 5 and 10 queries, and
re-ranking. Pair inliers and the street are cached in the work folder.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sfmap_tools.describe import vlad
from sfmap_tools.describe.features import Features, SiftFeatures
from sfmap_tools.describe.retrieve import verified_scores

GRIEF = Path(__file__).resolve().parents[2] / "shared" / "data" / "seasons_grief"
SETS = ("michigan_12sessions_5places", "stromovka_12sessions_5places")
SESSIONS, PLACES = 12, 10


def _images() -> list[np.ndarray]:
    out = []
    for session in range(1, SESSIONS + 1):
        for name in SETS:
            for place in range(1, 6):
                path = GRIEF / name / "images" / f"{session:02d}{place:02d}.jpg"
                out.append(cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB))
    return out


def _recall(descriptors_for: Callable[[int], np.ndarray], session: np.ndarray,
            at: int) -> float:
    """R@at over all ordered session pairs; ``descriptors_for(a)`` describes every image with
    the model used when session ``a`` is the database."""
    hits = total = 0
    for a in range(SESSIONS):
        descriptors = descriptors_for(a)
        database = descriptors[session == a]
        for b in range(SESSIONS):
            if a != b:
                ranked = np.argsort(-(descriptors[session == b] @ database.T), axis=1)
                hits += int((ranked[:, :at] == np.arange(PLACES)[:, None]).any(axis=1).sum())
                total += PLACES
    return hits / total


def _vlads(locals_: list[np.ndarray], fit: np.ndarray, clusters: int, dim: int,
           seed: int = 0) -> np.ndarray:
    """Unit descriptors of every image with the codebook and whitening fitted on ``fit``."""
    from scipy.cluster.vq import kmeans2

    rng = np.random.default_rng(seed)
    sample = np.concatenate([locals_[i][rng.choice(len(locals_[i]), min(400, len(locals_[i])),
                                                   replace=False)] for i in fit])
    codebook, _ = kmeans2(sample.astype(np.float64), clusters, minit="++", seed=seed)
    codebook = codebook.astype(np.float32)
    raw = np.stack([vlad._vlad(local, codebook) for local in locals_])
    mean, components = vlad.whitening(raw[fit], dim)
    components = vlad.dequantise_rows(*vlad.quantise_rows(components))  # as describe stores it
    projected = (raw - mean) @ components.T
    return projected / np.linalg.norm(projected, axis=1, keepdims=True)


def _pair_ms(features: list[Features], session: np.ndarray, pairs: int = 60) -> float:
    """Milliseconds to verify one query-candidate pair (SIFT matching + RANSAC)."""
    rng = np.random.default_rng(0)
    started = time.perf_counter()
    for _ in range(pairs):
        i, j = rng.choice(len(features), 2, replace=False)
        verified_scores(features[i], [features[j]])
    return 1000 * (time.perf_counter() - started) / pairs


def _rerank_recall(descriptors: np.ndarray, session: np.ndarray, features: list[Features],
                   k: int, cache: dict[tuple[int, int], int],
                   databases: tuple[int, ...] = tuple(range(SESSIONS))) -> float:
    """R@1 after re-ranking the top k by inliers (database sessions ``databases``)."""
    hits = total = 0
    for a in databases:
        db_index = np.where(session == a)[0]
        for b in range(SESSIONS):
            if a == b:
                continue
            for place, q in enumerate(np.where(session == b)[0]):
                order = np.argsort(-(descriptors[db_index] @ descriptors[q]))[:k]
                missing = [int(db_index[o]) for o in order if (q, int(db_index[o])) not in cache]
                for j, count in zip(missing, verified_scores(features[q],
                                                             [features[j] for j in missing])):
                    cache[(q, j)] = cache[(j, q)] = int(count)
                inliers = np.array([cache[(q, int(db_index[o]))] for o in order])
                hits += int(order[int(np.argmax(inliers))] == place)
                total += 1
    return hits / total


def _street(work: Path) -> tuple[list[np.ndarray], np.ndarray, list[np.ndarray], np.ndarray]:
    """The synthetic two-session street (300 m, as loc_bench): database = session A's every
    second frame (a map's spacing, 3.2 m), queries = session B (another lane, light and cars),
    with the camera positions of both."""
    from sfmap_tools.synth import SynthConfig, generate

    scene = work / "street"
    if not scene.exists():
        generate(scene, SynthConfig(length_m=300, sessions=2, seed=4))

    def session(name: str, step: int) -> tuple[list[np.ndarray], np.ndarray]:
        folder = scene / name
        truth = np.loadtxt(folder / "groundtruth.txt")[::step]
        names = [line.split()[1] for line in
                 (folder / "images.txt").read_text().splitlines()][::step]
        images = [cv2.cvtColor(cv2.imread(str(folder / n)), cv2.COLOR_BGR2RGB) for n in names]
        return images, truth[:, 1:4]

    database, db_xyz = session("session-a", 2)
    queries, q_xyz = session("session-b", 1)
    return database, db_xyz, queries, q_xyz


def _street_rows(work: Path, rerank: int) -> list[str]:
    """Single images, sequences of 5 and 10, and re-ranking on the synthetic street: the share
    of on-map queries (within 5 m of a database frame) whose top frame is within 10 m."""
    from sfmap_tools.describe.retrieve import sequence_similarity

    database, db_xyz, queries, q_xyz = _street(work)
    distance = np.linalg.norm(q_xyz[:, None] - db_xyz[None], axis=2)
    on_map = distance.min(axis=1) < 5.0
    rows = []
    sift = SiftFeatures(2048)
    for local in ("keypoints", "dense"):
        settings = vlad.VladSettings(local=local)
        model, raw = vlad.fit_vlad(database, database, settings=settings)
        db = np.stack([model.project(r) for r in raw])
        q = np.stack([model.describe(image) for image in queries])
        similarity = q @ db.T
        for length in (1, 5, 10):
            top = np.argmax(sequence_similarity(similarity, length), axis=1)
            hit = distance[np.arange(len(top)), top] < 10.0
            label = "single image" if length == 1 else f"sequence of {length}"
            rows.append(f"| street, {local} | {label} | {hit[on_map].mean():.3f} |")
        db_features = [sift.extract(image) for image in database]
        hits = []
        for k, image in enumerate(queries):
            if not on_map[k]:
                continue
            order = np.argsort(-similarity[k])[:rerank]
            inliers = verified_scores(sift.extract(image), [db_features[i] for i in order])
            hits.append(distance[k, order[int(np.argmax(inliers))]] < 10.0)
        rows.append(f"| street, {local} | single + re-ranking top {rerank} | "
                    f"{np.mean(hits):.3f} |")
    return rows


def _onnx_rows(images: list[np.ndarray], session: np.ndarray, dense: list[np.ndarray]
               ) -> list[str]:
    """Registered ONNX global models (``sfmap models export NAME``), alone and fused with the
    dense default (the sum of the two cosine similarities, each model fitted on the database
    session as ``sfmap describe`` would)."""
    from sfmap_tools.describe.models import ModelError, load_model

    rows = []
    per_session = [_vlads(dense, np.where(session == a)[0], 64, 128) for a in range(SESSIONS)]
    for name in ("mobilenetv2-gem", "xfeat-gem"):
        try:
            model = load_model(name, kind="global")
        except ModelError as exc:
            rows.append(f"| {name} | skipped: {exc} | | | | |")
            continue
        started = time.perf_counter()
        described = np.stack([model.describe(image) for image in images])
        ms = 1000 * (time.perf_counter() - started) / len(images)
        r1, r5 = (_recall(lambda a, d=described: d, session, k) for k in (1, 5))
        rows.append(f"| {name} | none | {described.shape[1]} | {2 * described.shape[1]} | "
                    f"{r1:.3f} | {r5:.3f} | {ms:.0f} |")
        hits = total = 0
        for a in range(SESSIONS):
            vlads, database = per_session[a], session == a
            for b in range(SESSIONS):
                if a != b:
                    query = session == b
                    score = vlads[query] @ vlads[database].T + \
                        described[query] @ described[database].T
                    hits += int((np.argmax(score, axis=1) == np.arange(PLACES)).sum())
                    total += PLACES
        rows.append(f"| {name} + dense VLAD (database), score sum | database | "
                    f"{described.shape[1]} + <= 9 | {2 * described.shape[1]} + <= 18 | "
                    f"{hits / total:.3f} | - | {ms:.0f} + dense |")
    return rows


def _cnn_layer_rows(images: list[np.ndarray], session: np.ndarray) -> list[str]:
    """GeM (p = 3) of each MobileNetV2 block's output (ImageNet weights, 512 x 192 input):
    which layer ``mobilenetv2-gem`` pools. Needs the export extra and the weights' wheel."""
    import torch

    from sfmap_tools.describe.model_export import _mobilenet_network

    network, _ = _mobilenet_network(torch)
    mean, std = np.array([0.485, 0.456, 0.406]), np.array([0.229, 0.224, 0.225])
    pooled: dict[int, list[np.ndarray]] = {}
    for image in images:
        x = (cv2.resize(image, (512, 192), interpolation=cv2.INTER_AREA) / 255.0 - mean) / std
        h = torch.from_numpy(x.transpose(2, 0, 1)[None].astype(np.float32))
        with torch.no_grad():
            for block, layer in enumerate(network.features, start=1):
                h = layer(h)
                g = h.clamp(min=1e-6).pow(3).mean(dim=(2, 3)).pow(1 / 3)[0].numpy()
                pooled.setdefault(block, []).append(g / np.linalg.norm(g))
    rows = []
    for block, vectors in pooled.items():
        d = np.stack(vectors)
        rows.append(f"| {block} | {d.shape[1]} | {_recall(lambda a, d=d: d, session, 1):.3f} |")
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rerank", type=int, default=10)
    parser.add_argument("--workdir", type=Path, default=Path("out/retrieval"))
    parser.add_argument("--cnn-layers", action="store_true",
                        help="also GeM of every MobileNetV2 block (needs the export extra)")
    options = parser.parse_args()
    if not GRIEF.is_dir():
        print(f"skipped: {GRIEF} is not present")
        return 0
    options.workdir.mkdir(parents=True, exist_ok=True)
    images = _images()
    session = np.repeat(np.arange(SESSIONS), PLACES)
    sift = SiftFeatures(2048)
    started = time.perf_counter()
    features = [sift.extract(image) for image in images]
    keypoint_ms = 1000 * (time.perf_counter() - started) / len(images)
    started = time.perf_counter()
    dense = [vlad.dense_rootsift(image) for image in images]
    dense_ms = 1000 * (time.perf_counter() - started) / len(images)
    keypoints = [vlad.rootsift(f.descriptors) for f in features]
    rows = []
    everything = np.arange(len(images))
    for label, locals_, ms in (("VLAD SIFT keypoints", keypoints, keypoint_ms),
                               ("VLAD dense RootSIFT (default)", dense, dense_ms)):
        for dim in (128, 32, 16):
            all_fit = _vlads(locals_, everything, 64, dim)
            rows.append((f"{label}, {dim}-D", "all", all_fit.shape[1],
                         _recall(lambda a, d=all_fit: d, session, 1),
                         _recall(lambda a, d=all_fit: d, session, 5), ms))
        per_session = [_vlads(locals_, np.where(session == a)[0], 64, 128)
                       for a in range(SESSIONS)]
        rows.append((f"{label}, 128-D", "database", "<= 9",
                     _recall(per_session.__getitem__, session, 1),
                     _recall(per_session.__getitem__, session, 5), ms))
    print("| descriptor | fitted on | dim | bytes/frame | R@1 | R@5 | ms/image |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for label, fit, dim, r1, r5, ms in rows:
        size = 2 * dim if isinstance(dim, int) else "<= 18"
        print(f"| {label} | {fit} | {dim} | {size} | {r1:.3f} | {r5:.3f} | {ms:.0f} |")
    for row in _onnx_rows(images, session, dense):
        print(row)
    if options.cnn_layers:
        print("\n| MobileNetV2 block | channels | GeM R@1 |\n| --- | --- | --- |")
        for row in _cnn_layer_rows(images, session):
            print(row)
    pair_ms = _pair_ms(features, session)
    cache_file = options.workdir / "grief_inliers.npy"
    inliers = np.load(cache_file) if cache_file.is_file() else np.full((120, 120), -1)
    cache = {(i, j): int(inliers[i, j]) for i, j in zip(*np.nonzero(inliers >= 0))}
    reranked = (("keypoints", keypoints, everything, 128, keypoint_ms),
                ("dense (default), fitted on the database", dense, None, 128, dense_ms))
    for label, locals_, fit, dim, ms_image in reranked:
        descriptors = (_vlads(locals_, fit, 64, dim) if fit is not None else None)
        for k in (3, options.rerank):
            hits = 0.0
            for a in range(SESSIONS):  # the database-fitted model of each database session
                d = descriptors if descriptors is not None else _vlads(
                    locals_, np.where(session == a)[0], 64, dim)
                hits += _rerank_recall(d, session, features, k, cache, databases=(a,)) / SESSIONS
            print(f"| {label} + re-ranking top {k} (SIFT, RANSAC F) | | | | {hits:.3f} | - | "
                  f"{ms_image:.0f} + {k} x {pair_ms:.0f} |")
    for (i, j), count in cache.items():
        inliers[i, j] = count
    np.save(cache_file, inliers)
    print("\n| set, descriptor | queries scored as | R@1 (top frame within 10 m) |")
    print("| --- | --- | --- |")
    for row in _street_rows(options.workdir, options.rerank):
        print(row)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
