"""``sfmap retrieve`` (issue 14): the pairs file, folders and maps as databases, verification
re-ranking on real cross-season images, sequence scores, and bad inputs."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from sfmap_format import open_map
from sfmap_tools.cli.app import app
from sfmap_tools.describe.retrieve import pairs_text, sequence_similarity

from .test_describe import _textured_map

runner = CliRunner()
GRIEF = Path(__file__).resolve().parents[2] / "shared" / "data" / "seasons_grief"


def _grief_sessions(tmp_path: Path, database: int, query: int) -> tuple[Path, Path]:
    """One session's ten places as the database, another session's as the queries."""
    if not GRIEF.is_dir():
        pytest.skip("../shared/data/seasons_grief is not present")
    folders = {}
    for role, session in (("db", database), ("q", query)):
        folder = tmp_path / role
        folder.mkdir()
        for tag, name in (("m", "michigan_12sessions_5places"),
                          ("s", "stromovka_12sessions_5places")):
            for place in range(1, 6):
                shutil.copy(GRIEF / name / "images" / f"{session:02d}{place:02d}.jpg",
                            folder / f"{tag}{place}.jpg")
        folders[role] = folder
    return folders["db"], folders["q"]


def _recall_at_1(pairs: Path) -> float:
    first = {}
    for query, name, _ in pairs_text(pairs):
        first.setdefault(query, name)
    return float(np.mean([q == n for q, n in first.items()]))


def test_pairs_file_from_a_folder_database_across_seasons(tmp_path):
    database, queries = _grief_sessions(tmp_path, 1, 7)  # January against July
    plain, reranked = tmp_path / "plain.txt", tmp_path / "reranked.txt"
    result = runner.invoke(app, ["retrieve", "--database", str(database), "--queries",
                                 str(queries), "-o", str(plain), "--top", "4", "--json"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.output)
    assert summary["queries"] == 10 and summary["database"] == 10
    rows = pairs_text(plain)
    assert len(rows) == 40 and {q for q, _, _ in rows} == {p.name for p in queries.iterdir()}
    for k in range(0, 40, 4):  # per query: four distinct database images, best first
        block = rows[k:k + 4]
        assert len({name for _, name, _ in block}) == 4
        assert [s for _, _, s in block] == sorted((s for _, _, s in block), reverse=True)
    result = runner.invoke(app, ["retrieve", "--database", str(database), "--queries",
                                 str(queries), "-o", str(reranked), "--top", "4", "--rerank",
                                 "4"])
    assert result.exit_code == 0, result.output
    assert "re-ranked top 4" in result.output
    # The dense default finds 8 of the 10 places half a year later (keypoints: 5 of 10).
    assert _recall_at_1(plain) >= 0.8
    # Re-ranking reorders each query's top 4 and keeps their cosine scores.
    before, after = pairs_text(plain), pairs_text(reranked)
    for k in range(0, 40, 4):
        assert sorted(before[k:k + 4]) == sorted(after[k:k + 4])
    assert _recall_at_1(reranked) >= 0.6


def test_a_map_database_describes_queries_with_its_stored_model(tmp_path):
    source = _textured_map(tmp_path / "m.sfmap.h5")
    described = tmp_path / "d.sfmap.h5"
    assert runner.invoke(app, ["describe", str(source), "-o", str(described), "--clusters",
                               "8"]).exit_code == 0
    queries = tmp_path / "q"
    queries.mkdir()
    with open_map(described) as m:  # the map's own images, as queries
        for i in range(len(m)):
            (queries / f"{m.frame(i).frame_id}.jpg").write_bytes(m.image_bytes(i))
    pairs = tmp_path / "pairs.txt"
    result = runner.invoke(app, ["retrieve", "--database", str(described), "--queries",
                                 str(queries), "-o", str(pairs), "--top", "1"])
    assert result.exit_code == 0, result.output
    for query, name, score in pairs_text(pairs):
        assert query == f"{name}.jpg" and score > 0.99  # each frame finds itself


def test_sequence_scores_follow_the_diagonal():
    rng = np.random.default_rng(0)
    similarity = rng.uniform(0, 0.5, (6, 20)).astype(np.float32)
    for t in range(6):
        similarity[t, 10 + t] = 0.6  # the true match moves along the database
    similarity[5, 3] = 0.9            # a single-image impostor for the last query
    assert int(np.argmax(similarity[5])) == 3
    scored = sequence_similarity(similarity, 4)
    assert int(np.argmax(scored[5])) == 15
    np.testing.assert_allclose(scored[5, 15], 0.6, atol=1e-6)
    np.testing.assert_array_equal(sequence_similarity(similarity, 1), similarity)
    slow = rng.uniform(0, 0.5, (8, 20)).astype(np.float32)
    for t in range(8):
        slow[t, 4 + t // 2] = 0.6  # a sparser database: half a frame per query
    slow[7, 15] = 0.9
    assert int(np.argmax(sequence_similarity(slow, 6)[7])) == 7


def test_bad_retrieve_inputs_name_the_problem(tmp_path):
    source = _textured_map(tmp_path / "m.sfmap.h5")
    queries = tmp_path / "q"
    queries.mkdir()
    out = tmp_path / "pairs.txt"
    missing = runner.invoke(app, ["retrieve", "--database", str(tmp_path / "nope"),
                                  "--queries", str(queries), "-o", str(out)])
    assert missing.exit_code == 2 and "database not found" in missing.output
    empty = runner.invoke(app, ["retrieve", "--database", str(source), "--queries",
                                str(queries), "-o", str(out)])
    assert empty.exit_code == 1 and "no JPEG or PNG images" in empty.output
    shutil.copy(Path(__file__).parent / "data" / "sfloc" / "video" / "images" /
                "1000.500000.png", queries / "a b.png")
    spaced = runner.invoke(app, ["retrieve", "--database", str(source), "--queries",
                                 str(queries), "-o", str(out)])
    assert spaced.exit_code == 1 and "whitespace" in spaced.output
    (queries / "a b.png").rename(queries / "ab.png")
    no_set = runner.invoke(app, ["retrieve", "--database", str(source), "--queries",
                                 str(queries), "-o", str(out)])
    assert no_set.exit_code == 1 and "run sfmap describe first" in no_set.output
    assert not out.exists()
    out.write_text("keep\n")
    exists = runner.invoke(app, ["retrieve", "--database", str(source), "--queries",
                                 str(queries), "-o", str(out)])
    assert exists.exit_code == 2 and out.read_text() == "keep\n"
