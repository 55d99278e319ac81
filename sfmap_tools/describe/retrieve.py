"""Image retrieval as a job of its own: rank database images for every query, write pairs.

The database is a folder of images (a VLAD model is fitted on it) or a map (its descriptor set,
queries described with the set's stored parameters, exactly as the map was). Ranking is by
cosine similarity of the global descriptors; then, optionally,

- **verification re-ranking** (:func:`verified_scores`): the top ``rerank`` candidates are
  matched with SIFT and ordered by the inlier count of a RANSAC fundamental matrix (the
  geometric check survives the appearance change that fools a global descriptor), ties kept in
  descriptor order;
- **sequence scores** (:func:`sequence_similarity`, SeqSLAM-style): when queries are a stream
  in time order without odometry, a query's similarity to database frame j becomes the mean
  similarity along a line through the last ``sequence`` queries and the frames ending at j,
  the best over a few database-frames-per-query speeds, so a stream beats single images where
  the database is a sequence too.

The output is an hloc-style pairs file: ``query database score`` per line, best first, where
the score is always the (sequence) cosine similarity; re-ranking changes the order only.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from sfmap_format import SfMap, open_map
from sfmap_format.writer import write_atomically

from ..common.imageio import read_image
from ..common.textio import image_files
from . import vlad
from .features import Features, SiftFeatures, match

__all__ = ["RetrievalOptions", "RetrievalSummary", "pairs_text", "query_model", "retrieve",
           "sequence_similarity", "verified_scores"]

MIN_MATCHES = 8  # a fundamental matrix needs eight


@dataclass(frozen=True)
class RetrievalOptions:
    top: int = 10                 # pairs written per query
    rerank: int = 0               # candidates re-ranked by geometric verification (0: none)
    sequence: int = 1             # queries in a sequence score (1: single images)
    descriptor_set: str | None = None  # map databases: the set (default: its only VLAD set)
    clusters: int = 64            # folder databases: the VLAD fitted on them
    dim: int = vlad.DEFAULT_DIM
    #: A registered ONNX global model (``sfmap models``) instead of a VLAD fitted on a folder
    #: database; for a map database, its set made by that model.
    model: str | None = None
    features: int = 2048          # SIFT features for re-ranking
    ransac_px: float = 3.0


@dataclass
class RetrievalSummary:
    queries: int = 0
    database: int = 0
    database_kind: str = ""
    descriptor: str = ""
    dim: int = 0
    reranked: int = 0
    sequence: int = 1
    seconds: float = 0.0
    ms_per_query: dict[str, float] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, object]:
        return asdict(self)


#: Database frames per query the sequence score tries (SeqSLAM's velocity search): map frames
#: are usually sparser than a query stream.
SEQUENCE_SPEEDS = (0.25, 0.5, 0.75, 1.0, 1.5, 2.0)


def sequence_similarity(similarity: NDArray[np.float32], length: int,
                        speeds: Sequence[float] = SEQUENCE_SPEEDS) -> NDArray[np.float32]:
    """SeqSLAM-style scores (Q, N): for query t and database frame j, the best over ``speeds``
    of the mean of ``similarity[t - k, j - round(speed * k)]`` over the last ``length``
    queries (fewer at the starts), both streams moving forward."""
    if length <= 1:
        return similarity
    q, n = similarity.shape
    best = np.full((q, n), -np.inf)
    for speed in speeds:
        total = np.zeros((q, n))
        count = np.zeros((q, n))
        for k in range(min(length, q)):
            shift = round(speed * k)
            if shift >= n:
                break
            total[k:, shift:] += similarity[:q - k, :n - shift]
            count[k:, shift:] += 1
        best = np.maximum(best, total / np.maximum(count, 1))
    return best.astype(np.float32)


def verified_scores(query: Features, candidates: Sequence[Features],
                    ransac_px: float = 3.0) -> NDArray[np.int64]:
    """Inliers of a RANSAC fundamental matrix between the query and each candidate (SIFT
    matches with the ratio test); 0 where fewer than eight matches survive."""
    inliers = np.zeros(len(candidates), np.int64)
    for k, candidate in enumerate(candidates):
        pairs = match(query, candidate, ratio=0.8)
        if len(pairs) < MIN_MATCHES:
            continue
        _, mask = cv2.findFundamentalMat(query.keypoints[pairs[:, 0]],
                                         candidate.keypoints[pairs[:, 1]], cv2.USAC_MAGSAC,
                                         ransac_px, 0.999, 2000)
        inliers[k] = 0 if mask is None else int(mask.sum())
    return inliers


def _names(paths: list[Path]) -> list[str]:
    """File names, which a pairs file separates with spaces: names with whitespace refused."""
    bad = next((p for p in paths if p.name != "".join(p.name.split())), None)
    if bad is not None:
        raise ValueError(f"{bad}: a pairs file separates names with spaces; rename images "
                         "whose names hold whitespace")
    return [p.name for p in paths]


def _load(path: Path) -> NDArray[np.uint8]:
    image, reason = read_image(path, cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError(f"{path}: {reason}")
    return np.asarray(cv2.cvtColor(np.asarray(image, np.uint8), cv2.COLOR_BGR2RGB), np.uint8)


class _Database:
    """Names, unit descriptors and a way to get images back for re-ranking."""

    def __init__(self, names: list[str], descriptors: NDArray[np.float32],
                 image: Callable[[int], NDArray[np.uint8]],
                 describe: Callable[[NDArray[np.uint8]], NDArray[np.float32]], kind: str,
                 descriptor: str) -> None:
        self.names, self.descriptors, self.image = names, descriptors, image
        self.describe, self.kind, self.descriptor = describe, kind, descriptor


def _folder_database(folder: Path, options: RetrievalOptions,
                     warnings: list[str]) -> _Database:
    paths = image_files(folder)
    if options.model is not None:
        if not paths:
            raise ValueError(f"{folder}: no JPEG or PNG images")
        onnx = _registered_global(options.model)
        rows = np.stack([onnx.describe(_load(p)) for p in paths])
        return _Database(_names(paths), rows, lambda i: _load(paths[i]), onnx.describe,
                         "folder", onnx.card.describe())
    if len(paths) < 3:
        raise ValueError(f"{folder}: {len(paths)} images; a database needs at least 3 to fit "
                         "its descriptor model on")
    images = (_load(p) for p in paths)
    model, raw = vlad.fit_vlad(images, (_load(p) for p in paths), clusters=options.clusters,
                               dim=options.dim)
    if model.dim < options.dim:
        warnings.append(f"{folder}: the database's VLADs span {model.dim} dimensions; the "
                        f"descriptors are {model.dim}-D, not {options.dim}")
    rows = np.stack([model.project(r) for r in raw])
    return _Database(_names(paths), rows, lambda i: _load(paths[i]), model.describe, "folder",
                     vlad.NAME)


def _registered_global(name: str) -> Any:
    from .models import ModelError, load_model

    try:
        return load_model(name, kind="global")
    except ModelError as exc:
        raise ValueError(f"--model {name}: {exc}") from None


def _map_database(path: Path, options: RetrievalOptions, stack: contextlib.ExitStack
                  ) -> _Database:
    sfmap = stack.enter_context(open_map(path))
    chosen = options.descriptor_set
    if chosen is None and options.model is not None:
        made = [n for n, i in sfmap.descriptor_sets.items() if i.card.name == options.model]
        if not made:
            raise ValueError(f"{path}: no descriptor set made by {options.model} (sets: "
                             f"{', '.join(sfmap.descriptor_sets) or 'none'}); add one with "
                             f"sfmap describe --model {options.model}")
        chosen = made[0]
    name, model = query_model(sfmap, chosen)
    rows = np.asarray(sfmap.descriptors(name), np.float32)
    names = [sfmap.frame(i).frame_id for i in range(len(sfmap))]
    return _Database(names, rows, sfmap.image, model.describe, "map", name)


def query_model(sfmap: SfMap, descriptor_set: str | None = None) -> tuple[str, Any]:
    """The map's descriptor set (the one given, or its only one) and the model that
    describes query images exactly as its rows were made: a VLAD from the stored parameters,
    or the registered ONNX model of the same identity (refused when it differs);
    ``ValueError`` saying which sets there are."""
    sets = list(sfmap.descriptor_sets)
    name = descriptor_set or (sets[0] if len(sets) == 1 else None)
    if name is None or name not in sfmap.descriptor_sets:
        raise ValueError(f"{sfmap.path}: choose a descriptor set with --set (sets: "
                         f"{', '.join(sets) or 'none; run sfmap describe first'})")
    info = sfmap.descriptor_sets[name]
    if vlad.is_vlad(info.card):
        return name, vlad.VladModel.from_params(info, sfmap.descriptor_params(name))
    model = _registered_global(info.card.name)
    if model.card.identity != info.card.identity:
        raise ValueError(f"{sfmap.path}: set {name!r} was made by {info.card.describe()}, the "
                         f"registered model is {model.card.describe()}; refusing to compare "
                         "descriptors of different models (register the map's model)")
    return name, model


def retrieve(database: str | Path, queries: str | Path, output: str | Path,
             options: RetrievalOptions = RetrievalOptions(), overwrite: bool = False,
             progress: Callable[[int], None] | None = None) -> RetrievalSummary:
    """Rank the database for every query image (in name order) and write the pairs file;
    ``progress(1)`` is called as each query is described."""
    started = time.perf_counter()
    database, queries, output = Path(database), Path(queries), Path(output)
    if output.exists() and not overwrite:
        raise FileExistsError(f"{output}: output exists; pass --overwrite to replace it")
    if not queries.is_dir():
        raise ValueError(f"{queries}: not a folder of query images")
    query_paths = image_files(queries)
    if not query_paths:
        raise ValueError(f"{queries}: no JPEG or PNG images")
    query_names = _names(query_paths)
    summary = RetrievalSummary(sequence=options.sequence)
    with contextlib.ExitStack() as stack:
        db = (_folder_database(database, options, summary.warnings) if database.is_dir()
              else _map_database(database, options, stack))
        lines = _rank(db, query_paths, query_names, options, summary, progress)
    write_atomically(output, "".join(lines).encode("utf-8"), overwrite=overwrite)
    summary.seconds = round(time.perf_counter() - started, 3)
    return summary


def _rank(db: _Database, query_paths: list[Path], query_names: list[str],
          options: RetrievalOptions, summary: RetrievalSummary,
          progress: Callable[[int], None] | None) -> list[str]:
    """The pairs lines of every query, best first (see the module)."""
    summary.database, summary.database_kind = len(db.names), db.kind
    summary.descriptor, summary.dim = db.descriptor, int(db.descriptors.shape[1])
    timings = {"describe": 0.0, "rerank": 0.0}
    described = []
    for path in query_paths:
        t = time.perf_counter()
        described.append(db.describe(_load(path)))
        timings["describe"] += time.perf_counter() - t
        if progress is not None:
            progress(1)  # one more query described
    similarity = sequence_similarity(np.stack(described) @ db.descriptors.T, options.sequence)
    top, rerank = min(options.top, len(db.names)), min(options.rerank, len(db.names))
    sift = SiftFeatures(options.features)
    cache: dict[int, Features] = {}
    lines: list[str] = []
    for q, path in enumerate(query_paths):
        order = np.argsort(-similarity[q], kind="stable")
        if rerank:
            t = time.perf_counter()
            head = order[:rerank]
            candidates = [cache.setdefault(int(i), sift.extract(db.image(int(i))))
                          for i in head]
            inliers = verified_scores(sift.extract(_load(path)), candidates, options.ransac_px)
            order = np.concatenate([head[np.argsort(-inliers, kind="stable")], order[rerank:]])
            timings["rerank"] += time.perf_counter() - t
        lines.extend(f"{query_names[q]} {db.names[i]} {similarity[q, i]:.6f}\n"
                     for i in order[:top])
    summary.queries, summary.reranked = len(query_paths), rerank
    summary.ms_per_query = {k: round(1000 * v / len(query_paths), 2) for k, v in timings.items()}
    return lines


def pairs_text(path: str | Path) -> list[tuple[str, str, float]]:
    """The rows of a pairs file (``query database score``)."""
    rows = []
    for line in Path(path).read_text(encoding="utf-8").splitlines():
        query, name, score = line.rsplit(" ", 2)
        rows.append((query, name, float(score)))
    return rows
