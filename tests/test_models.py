"""ONNX descriptor models: registry, describe with a registered model, localizer identity."""

import json

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper
from typer.testing import CliRunner

from sfmap_format import open_map, validate
from sfmap_tools.cli.app import app
from sfmap_tools.describe.models import ModelError, add_model, list_models, load_model
from sfmap_tools.localize import Localizer, LocalizerConfig, LocalizerError

from .conftest import write_test_map
from .test_describe import _textured_map

runner = CliRunner()


def _onnx_model(path, dim: int = 12, seed: int = 0):
    """A real ONNX graph: 4x4 average pooling of the 3 x 32 x 48 input, then a linear map."""
    weights = np.random.default_rng(seed).normal(size=(3 * 8 * 12, dim)).astype(np.float32)
    graph = helper.make_graph(
        [helper.make_node("AveragePool", ["image"], ["pooled"], kernel_shape=[4, 4],
                          strides=[4, 4]),
         helper.make_node("Flatten", ["pooled"], ["flat"], axis=1),
         helper.make_node("MatMul", ["flat", "w"], ["descriptor"])],
        "tiny", [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, 32, 48])],
        [helper.make_tensor_value_info("descriptor", TensorProto.FLOAT, [1, dim])],
        initializer=[numpy_helper.from_array(weights, "w")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, path)
    return path


def _card(path, dim: int = 12, **extra):
    card = {"name": "tiny", "version": "1", "dim": dim, "output": "descriptor",
            "input": {"name": "image", "height": 32, "width": 48, "colour": "RGB",
                      "scale": 1 / 255, "mean": [0.5, 0.5, 0.5], "std": [0.25, 0.25, 0.25]},
            **extra}
    path.write_text(json.dumps(card))
    return path


def test_models_add_checks_the_card_and_stores_the_digest(tmp_path):
    onnx_path = _onnx_model(tmp_path / "tiny.onnx")
    registry = tmp_path / "models"
    entry = add_model(onnx_path, _card(tmp_path / "card.json"), registry)
    assert len(entry.card.weights_sha256) == 64
    assert [c["name"] for c in list_models(registry)] == ["tiny"]
    vector = load_model("tiny", directory=registry).describe(
        np.random.default_rng(0).integers(0, 255, (60, 90, 3), dtype=np.uint8))
    assert vector.shape == (12,) and abs(np.linalg.norm(vector) - 1) < 1e-5
    with pytest.raises(ModelError, match="gives 12 values, the card says dim 7"):
        add_model(onnx_path, _card(tmp_path / "bad.json", dim=7), tmp_path / "other")
    with pytest.raises(ModelError, match="is registered"):
        add_model(onnx_path, _card(tmp_path / "card.json"), registry)
    with pytest.raises(ModelError, match="no model 'nope'"):
        load_model("nope", directory=registry)


def test_describe_and_localize_with_a_registered_model(tmp_path, monkeypatch):
    monkeypatch.setenv("SFMAP_MODEL_DIR", str(tmp_path / "models"))
    onnx_path = _onnx_model(tmp_path / "tiny.onnx")
    result = runner.invoke(app, ["models", "add", str(onnx_path), "--card",
                                 str(_card(tmp_path / "card.json"))])
    assert result.exit_code == 0, result.output
    listed = json.loads(runner.invoke(app, ["models", "list", "--json"]).output)
    assert listed["models"][0]["name"] == "tiny"
    source = _textured_map(tmp_path / "m.sfmap.h5")
    out = tmp_path / "d.sfmap.h5"
    result = runner.invoke(app, ["describe", str(source), "-o", str(out), "--model", "tiny"])
    assert result.exit_code == 0, result.output
    assert validate(out).valid
    model = load_model("tiny")
    with open_map(out) as m:
        assert m.descriptor_sets["tiny"].card.identity == model.card.identity
        rows = np.asarray(m.descriptors("tiny"), np.float32)
        np.testing.assert_allclose(rows[3], model.describe(m.image(3)), atol=2e-3)
    # The localizer describes queries with the registered model of the map's set ...
    with_depth = write_test_map(tmp_path / "depth.sfmap.h5")
    described = tmp_path / "depth-d.sfmap.h5"
    assert runner.invoke(app, ["describe", str(with_depth), "-o", str(described), "--model",
                               "tiny"]).exit_code == 0
    config = LocalizerConfig(descriptor_set="tiny")
    with Localizer.from_map(described, config) as localizer:
        assert localizer.model.card.identity == model.card.identity
    # ... and refuses another model registered under the same name, naming both.
    other = _onnx_model(tmp_path / "other.onnx", seed=1)
    add_model(other, _card(tmp_path / "card2.json"), overwrite=True)
    with pytest.raises(LocalizerError, match="refusing to compare"):
        Localizer.from_map(described, config)
