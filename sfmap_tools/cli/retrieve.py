"""``sfmap retrieve``: rank database images for query images and write a pairs file."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from .common import EXIT_USAGE, fail, progress_bar, refuse_output, report
from .options import JSON, OVERWRITE


def retrieve_command(
    database: Annotated[Path, typer.Option(help="A folder of images (a VLAD model is fitted "
                                                "on it) or a map (its VLAD descriptor set).")],
    queries: Annotated[Path, typer.Option(help="Folder of query images (name order; the "
                                               "time order for --sequence).")],
    output: Annotated[Path, typer.Option("-o", "--output", help="pairs.txt to write: 'query "
                                                                "database score' per line.")],
    top: Annotated[int, typer.Option(help="Database images listed per query.", min=1)] = 10,
    rerank: Annotated[int, typer.Option(help="Re-rank this many top candidates by geometric "
                                             "verification (SIFT, RANSAC fundamental "
                                             "matrix); 0 disables.", min=0)] = 0,
    sequence: Annotated[int, typer.Option(help="Score queries as a sequence of this many "
                                               "(SeqSLAM-style, database in order too); 1 "
                                               "scores single images.", min=1)] = 1,
    descriptor_set: Annotated[str | None, typer.Option("--set", help="Map databases: the "
                                                                     "descriptor set.")] = None,
    clusters: Annotated[int, typer.Option(help="Folder databases: VLAD codebook size.",
                                          min=2)] = 64,
    dim: Annotated[int, typer.Option(help="Folder databases: descriptor dimension (at most "
                                          "what the images span).", min=2)] = 32,
    model: Annotated[str | None, typer.Option(help="A registered ONNX global model (sfmap "
                                                   "models export mobilenetv2-gem) instead "
                                                   "of a VLAD fitted on a folder database; a "
                                                   "map database: its set by that model.")]
    = None,
    overwrite: OVERWRITE = False,
    json_output: JSON
    = False,
) -> None:
    """Rank the database for every query image by global-descriptor similarity, optionally
    re-ranked by geometric verification or scored as a sequence, and write an hloc-style pairs
    file (best first; the score column is the cosine similarity). Also how to make retrieval
    pairs for your own SfM.

    Example: sfmap retrieve --database city.sfmap.h5 --queries winter/ -o pairs.txt --rerank 10

    Example: sfmap retrieve --database summer/ --queries winter/ --model mobilenetv2-gem -o
    pairs.txt
    """
    from sfmap_tools.describe.retrieve import RetrievalOptions, retrieve

    refuse_output(output, overwrite)
    if not database.exists():
        raise fail(f"{database}: database not found (a folder of images or a map)", EXIT_USAGE)
    options = RetrievalOptions(top=top, rerank=rerank, sequence=sequence,
                               descriptor_set=descriptor_set, clusters=clusters, dim=dim,
                               model=model)
    with progress_bar("describing queries", None, enabled=not json_output) as advance:
        summary = retrieve(database, queries, output, options, overwrite=overwrite,
                           progress=advance)
    report(summary, json_output, lambda done: [
        f"wrote {output}: {done.queries} queries x top {min(top, done.database)} of "
        f"{done.database} database images ({done.descriptor}, {done.dim}-D"
        + (f", re-ranked top {done.reranked}" if done.reranked else "") + ")"])


def register(app: typer.Typer) -> None:
    app.command("retrieve")(retrieve_command)
