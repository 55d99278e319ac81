"""The committed conformance corpus: every file gives exactly its expected validator result."""

import json
from pathlib import Path

import pytest

from sfmap_format import validate
from sfmap_format.tiles import validate_tileset

CORPUS = Path(__file__).resolve().parents[1] / "spec" / "conformance"
SCHEMAS = Path(__file__).resolve().parents[1] / "spec" / "schema"
EXPECTED = json.loads((CORPUS / "expected.json").read_text())


def _validate(path: Path):
    return validate_tileset(path) if path.suffix == ".json" else validate(path)


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_corpus_file_gives_expected_result(name):
    expected = EXPECTED[name]
    report = _validate(CORPUS / name)
    assert report.exit_code == expected["exit_code"], [str(f) for f in report.findings]
    assert report.requirements_broken == sorted(expected["requirements"])
    assert sorted({f.requirement for f in report.warnings}) == expected.get("warnings", [])
    for finding in report.errors:
        assert finding.location and finding.message


def test_corpus_size_meets_the_spec():
    valid = [n for n in EXPECTED if n.startswith("valid/")]
    invalid = [n for n in EXPECTED if n.startswith("invalid/")]
    assert len({Path(n).name.split(".")[0] for n in valid}) >= 6
    assert {n.rsplit(".", 1)[1] for n in valid} == {"h5", "zip"}
    assert len(invalid) >= 20


def test_generator_reproduces_the_expected_results(tmp_path):
    import importlib.util

    spec = importlib.util.spec_from_file_location("generate", CORPUS / "generate.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.generate(tmp_path) == EXPECTED, \
        "corpus is stale: run spec/conformance/generate.py"


def test_manifests_match_the_json_schemas():
    jsonschema = pytest.importorskip("jsonschema")
    from referencing import Registry, Resource

    schemas = {p.name: json.loads(p.read_text()) for p in SCHEMAS.glob("*.json")}
    registry = Registry().with_resources(
        (s["$id"], Resource.from_contents(s)) for s in schemas.values())
    manifest_validator = jsonschema.Draft202012Validator(schemas["manifest.schema.json"],
                                                        registry=registry)
    tileset_validator = jsonschema.Draft202012Validator(schemas["tileset.schema.json"],
                                                       registry=registry)
    from sfmap_format.reader import open_storage

    for path in sorted((CORPUS / "valid").iterdir()):
        if "newer_minor" in path.name:
            continue
        storage = open_storage(path)
        try:
            manifest = json.loads(storage.manifest_bytes())
        finally:
            storage.close()
        manifest_validator.validate(manifest)
    for name in ("valid", "enu_valid"):
        tileset_validator.validate(json.loads((CORPUS / "tiles" / f"{name}.sfmap-tiles.json")
                                              .read_text()))


def test_readers_decode_every_codec_and_name_an_undeclared_one():
    from sfmap_format import FormatError, open_map

    for name in ("webp_images", "avif_images", "version_1_3_jpeg_only"):
        with open_map(CORPUS / "valid" / f"{name}.sfmap.zip") as sfmap:
            assert sfmap.image(0).shape == (24, 32, 3)
    with open_map(CORPUS / "invalid" / "image_codec_not_declared.sfmap.zip") as sfmap, \
            pytest.raises(FormatError, match="AVIF") as raised:
        sfmap.image(1)
    assert raised.value.requirement == "IMG-4" and "frames[s0-0001].image" in str(raised.value)
