"""ONNX models: a registry folder of ``.onnx`` files with model cards.

Three kinds. A ``global`` model (the default kind) maps an image to one descriptor:
``sfmap models add MODEL.onnx --card CARD.json`` registers one (an EigenPlaces, CosPlace or
MixVPR export, say) without code changes, and ``sfmap describe --model NAME`` and the
localizer then use it through onnxruntime. A ``local-features`` model gives keypoints and
descriptors for matching (XFeat, written by ``sfmap models export xfeat``); the localizer
uses it with ``LocalizerConfig(features=NAME)``. A ``matcher`` (LighterGlue, written by
``sfmap models export lighterglue``) pairs two images' features of the model its card names
(``features``), used with ``LocalizerConfig(matcher=NAME)``. A global card is JSON:

```json
{"name": "eigenplaces", "version": "resnet50-512", "dim": 512,
 "input": {"name": "image", "height": 384, "width": 512, "colour": "RGB",
           "scale": 0.00392156862745098, "mean": [0.485, 0.456, 0.406],
           "std": [0.229, 0.224, 0.225]},
 "output": "descriptor"}
```

The input is NCHW float32: the image resized to ``width x height``, times ``scale``, minus
``mean``, over ``std`` (``colour: gray`` gives one channel). A local-features card has
``"kind": "local-features"``, ``outputs`` naming its ``keypoints`` (k, 2; pixels of the model
input), ``scores`` (k,; zero marks padding) and ``descriptors`` (k, dim) outputs, and an
optional ``matching`` rule (``min_similarity``, ``ratio``). A matcher card names its six
``inputs`` (keypoints, descriptors of each image, then each image's (width, height)),
``outputs`` ``matches`` (per keypoint of the first image, an index into the second or -1) and
``scores``, and the ``features`` it matches. The registry stores the model's SHA-256 as the
card's weights digest, so a map's descriptor set names exactly the file that made it. The
folder is ``$SFMAP_MODEL_DIR``, else ``$XDG_CACHE_HOME/sfmap/models``
(``~/.cache/sfmap/models``).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from sfmap_format import DescriptorSetInfo, ModelCard
from sfmap_format.writer import write_atomically

from ..common.errors import ToolError
from .features import Features, match

__all__ = ["KINDS", "ModelError", "OnnxDescriptor", "OnnxLocalFeatures", "OnnxMatcher",
           "OnnxModel",
           "add_model", "card_identity", "list_models", "load_by_identity", "load_model",
           "model_dir"]

#: Models ``sfmap models export`` writes (see :mod:`sfmap_tools.describe.model_export`).
EXPORTABLE = ("xfeat", "lighterglue", "xfeat-gem", "mobilenetv2-gem")
#: Model kinds and the card keys each needs besides name, version and dim.
KINDS = {"global": ("input", "output"), "local-features": ("input", "outputs"),
         "matcher": ("inputs", "outputs", "features")}
#: Keys a card's ``outputs`` must name, per kind.
OUTPUTS = {"local-features": ("keypoints", "scores", "descriptors"),
           "matcher": ("matches", "scores")}


class ModelError(ToolError):
    """A model or its card cannot be used; the message names the file and the field."""


def model_dir(override: str | os.PathLike[str] | None = None) -> Path:
    if override is not None:
        return Path(override)
    if os.environ.get("SFMAP_MODEL_DIR"):
        return Path(os.environ["SFMAP_MODEL_DIR"])
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return cache / "sfmap" / "models"


def _input_tensor(image: NDArray[np.uint8], spec: dict[str, Any]) -> NDArray[np.float32]:
    """The card's input (1, C, height, width) float32 for an RGB or grey image: resized,
    colour-converted, times ``scale``, minus ``mean``, over ``std``."""
    size = (int(spec["width"]), int(spec["height"]))
    colour = spec.get("colour", "RGB")
    if colour == "gray":
        pixels = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    else:
        pixels = image if image.ndim == 3 else cv2.cvtColor(image, cv2.COLOR_GRAY2RGB)
        pixels = pixels[..., ::-1] if colour == "BGR" else pixels
    resized = cv2.resize(pixels, size, interpolation=cv2.INTER_AREA).astype(np.float32)
    mean = np.asarray(spec.get("mean", 0.0), np.float32)
    std = np.asarray(spec.get("std", 1.0), np.float32)
    x = np.asarray((resized * np.float32(spec.get("scale", 1 / 255)) - mean) / std, np.float32)
    x = x[None] if x.ndim == 2 else x.transpose(2, 0, 1)
    return np.ascontiguousarray(x[None], np.float32)


def _session(path: Path) -> Any:
    import onnxruntime

    return onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])


@dataclass(frozen=True)
class OnnxDescriptor:
    """A registered global-descriptor model (card ``kind: global``), run with onnxruntime."""

    card: ModelCard
    path: Path
    input: dict[str, Any]
    output: str

    def __post_init__(self) -> None:
        object.__setattr__(self, "_session", _session(self.path))

    def describe(self, image: NDArray[np.uint8]) -> NDArray[np.float32]:
        """The unit-norm descriptor (dim,) of an RGB (or grey) image."""
        batch = _input_tensor(image, self.input)
        out = self._session.run([self.output], {self.input["name"]: batch})[0]  # type: ignore[attr-defined]
        vector = np.asarray(out, np.float32).reshape(-1)
        return vector / max(float(np.linalg.norm(vector)), 1e-12)

    def descriptor_set(self, name: str | None = None) -> DescriptorSetInfo:
        return DescriptorSetInfo(name=name or self.card.name, card=self.card)


@dataclass(frozen=True)
class OnnxLocalFeatures:
    """A registered local-feature model (card ``kind: local-features``, e.g. XFeat from
    ``sfmap models export xfeat``): keypoints in the caller's image pixels, unit descriptors,
    matched by mutual nearest neighbour above the card's similarity floor."""

    card: ModelCard
    path: Path
    input: dict[str, Any]
    outputs: dict[str, str]
    min_similarity: float | None = None
    ratio: float | None = None
    sorted_by_strength: bool = True          # the graph's top-k output is by score

    def __post_init__(self) -> None:
        object.__setattr__(self, "_session", _session(self.path))

    @property
    def name(self) -> str:
        return self.card.name

    @property
    def identity(self) -> str:
        return card_identity(self.card.to_dict())

    def extract(self, image: NDArray[np.uint8]) -> Features:
        batch = _input_tensor(image, self.input)
        names = [self.outputs[k] for k in ("keypoints", "scores", "descriptors")]
        keypoints, scores, descriptors = self._session.run(  # type: ignore[attr-defined]
            names, {self.input["name"]: batch})
        keep = np.asarray(scores).reshape(-1) > 0        # zero scores are padding slots
        scale = np.array([image.shape[1] / batch.shape[3], image.shape[0] / batch.shape[2]],
                         np.float32)
        return Features(np.asarray(keypoints, np.float32)[keep] * scale,
                        np.asarray(descriptors, np.float32)[keep])

    def match(self, a: Features, b: Features) -> NDArray[np.intp]:
        return match(a, b, ratio=self.ratio, min_similarity=self.min_similarity)


@dataclass(frozen=True)
class OnnxMatcher:
    """A registered learned matcher (card ``kind: matcher``, e.g. LighterGlue from ``sfmap
    models export lighterglue``) for the features of the model its card names."""

    card: ModelCard
    path: Path
    inputs: tuple[str, ...]
    outputs: dict[str, str]
    features: str                      # the local-features model it matches

    def __post_init__(self) -> None:
        object.__setattr__(self, "_session", _session(self.path))

    def match(self, a: Features, b: Features, size_a: tuple[int, int],
              size_b: tuple[int, int]) -> NDArray[np.intp]:
        """Index pairs (K, 2) into ``a`` and ``b``; sizes are (width, height) in pixels."""
        if len(a.keypoints) < 4 or len(b.keypoints) < 4:
            return np.zeros((0, 2), np.intp)
        values = (a.keypoints[None], a.descriptors[None], b.keypoints[None], b.descriptors[None],
                  np.array([size_a], np.float32), np.array([size_b], np.float32))
        feeds = {name: np.ascontiguousarray(v, np.float32)
                 for name, v in zip(self.inputs, values)}
        matches = self._session.run([self.outputs["matches"]], feeds)[0]  # type: ignore[attr-defined]
        matches = np.asarray(matches).reshape(-1)
        rows = np.flatnonzero(matches >= 0)
        return np.column_stack([rows, matches[rows]]).astype(np.intp)


OnnxModel = OnnxDescriptor | OnnxLocalFeatures | OnnxMatcher


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as stream:
        for block in iter(lambda: stream.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _read_card(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise ModelError(f"{path}: not a readable JSON card ({exc})") from None
    kind = data.get("kind", "global")
    if kind not in KINDS:
        raise ModelError(f"{path}: card 'kind' is {kind!r}; known: {', '.join(KINDS)}")
    for key in ("name", "version", "dim", *KINDS[kind]):
        if key not in data:
            raise ModelError(f"{path}: card lacks {key!r}")
    for key in OUTPUTS.get(kind, ()):
        if key not in data["outputs"]:
            raise ModelError(f"{path}: card 'outputs' lacks {key!r}")
    if kind == "matcher" and len(data["inputs"]) != 6:
        raise ModelError(f"{path}: a matcher card names six inputs (keypoints0, "
                         "descriptors0, keypoints1, descriptors1, size0, size1)")
    for key in ("name", "height", "width") if "input" in KINDS[kind] else ():
        if key not in data["input"]:
            raise ModelError(f"{path}: card 'input' lacks {key!r}")
    return data


def _entry(data: dict[str, Any], onnx_path: Path) -> OnnxModel:
    card = ModelCard(name=str(data["name"]), version=str(data["version"]), dim=int(data["dim"]),
                     metric=data.get("metric", "cosine"), normalization="l2",
                     preprocessing=dict(data.get("input", {})),
                     weights_sha256=str(data["weights_sha256"]),
                     description=str(data.get("description", "")))
    if data.get("kind", "global") == "global":
        return OnnxDescriptor(card, onnx_path, dict(data["input"]), str(data["output"]))
    if data["kind"] == "matcher":
        return OnnxMatcher(card, onnx_path, tuple(data["inputs"]), dict(data["outputs"]),
                           str(data["features"]))
    rule = data.get("matching", {})
    return OnnxLocalFeatures(card, onnx_path, dict(data["input"]), dict(data["outputs"]),
                             rule.get("min_similarity"), rule.get("ratio"))


def _probe(model: OnnxModel, data: dict[str, Any]) -> tuple[int, ...]:
    """Run the model once on generated input of its size; the descriptor shape it takes or
    gives (a matcher fed descriptors of the wrong size raises)."""
    rng = np.random.default_rng(0)
    if isinstance(model, OnnxMatcher):
        descriptors = rng.normal(size=(64, int(data["dim"]))).astype(np.float32)
        features = Features(rng.uniform(0, 100, (64, 2)).astype(np.float32),
                            descriptors / np.linalg.norm(descriptors, axis=1, keepdims=True))
        model.match(features, features, (128, 96), (128, 96))
        return (int(data["dim"]),)
    image = rng.integers(0, 256, (int(data["input"]["height"]), int(data["input"]["width"]), 3),
                         dtype=np.uint8)
    if isinstance(model, OnnxDescriptor):
        return model.describe(image).shape
    return model.extract(image).descriptors.shape[1:]


def add_model(onnx_path: str | os.PathLike[str], card_path: str | os.PathLike[str],
              directory: str | os.PathLike[str] | None = None, overwrite: bool = False
              ) -> OnnxModel:
    """Check and register a model: it must load, take the card's input and give ``dim``
    values; the card is stored with the file's digest."""
    onnx_path, card_path = Path(onnx_path), Path(card_path)
    if not onnx_path.is_file():
        raise ModelError(f"{onnx_path}: model file not found")
    data = _read_card(card_path)
    if str(data["name"]).startswith("vlad-"):
        raise ModelError(f"{card_path}: names starting 'vlad-' belong to the built-in VLAD")
    digest = _sha256(onnx_path)
    if data.get("weights_sha256") not in (None, "", digest):
        raise ModelError(f"{card_path}: weights_sha256 does not match {onnx_path}")
    data["weights_sha256"] = digest
    try:
        model = _entry(data, onnx_path)
        probe = _probe(model, data)
    except ModelError:
        raise
    except Exception as exc:  # noqa: BLE001 - onnxruntime raises its own types; named below
        raise ModelError(f"{onnx_path}: does not run with card {card_path} ({exc})") from None
    if probe != (int(data["dim"]),):
        raise ModelError(f"{onnx_path}: gives {probe[0]} values, the card says "
                         f"dim {data['dim']}")
    folder = model_dir(directory)
    folder.mkdir(parents=True, exist_ok=True)
    stem = f"{data['name']}-{data['version']}"
    target = folder / f"{stem}.onnx"
    if target.exists() and not overwrite:
        raise ModelError(f"{target}: a model {stem} is registered; pass overwrite")
    temporary = folder / f".{stem}.onnx.tmp"
    shutil.copyfile(onnx_path, temporary)
    os.replace(temporary, target)
    data["file"] = target.name
    write_atomically(folder / f"{stem}.json", (json.dumps(data, indent=2) + "\n").encode(),
                     overwrite=True)
    return _entry(data, target)


def card_identity(card: dict[str, Any]) -> str:
    """A local-features model's identity as descriptor sets record it: name, version and
    the first 16 hex digits of the ONNX file's SHA-256."""
    return f"{card['name']}-{card['version']}-{card['weights_sha256'][:16]}"


def load_by_identity(name: str, identity: str, kind: str,
                     directory: str | os.PathLike[str] | None = None) -> OnnxModel:
    """The registered version of ``name`` whose identity is ``identity``, or an error naming
    what is registered."""
    cards = [c for c in list_models(directory) if c["name"] == name]
    for card in cards:
        if card_identity(card) == identity:
            return load_model(name, card["version"], directory, kind)
    found = ", ".join(card_identity(c) for c in cards) or "none"
    raise ModelError(f"no registered {name!r} is {identity} (registered: {found}); export or "
                     "add that model")


def list_models(directory: str | os.PathLike[str] | None = None) -> list[dict[str, Any]]:
    """The registered cards (with their file names)."""
    folder = model_dir(directory)
    if not folder.is_dir():
        return []
    return [json.loads(p.read_text()) for p in sorted(folder.glob("*.json"))]


def load_model(name: str, version: str | None = None,
               directory: str | os.PathLike[str] | None = None, kind: str | None = None
               ) -> OnnxModel:
    """A registered model by name, ``NAME@VERSION`` or name and version (the version is
    needed when several are registered); with ``kind``, an error unless it is a model of
    that kind."""
    if version is None and "@" in name:
        name, version = name.split("@", 1)
    folder = model_dir(directory)
    cards = [c for c in list_models(folder)
             if c["name"] == name and (version is None or c["version"] == version)]
    if not cards:
        known = ", ".join(f"{c['name']} {c['version']}" for c in list_models(folder)) or "none"
        how = (f"export it with sfmap models export {name}" if name in EXPORTABLE
               else "add it with sfmap models add")
        raise ModelError(f"no model {name!r}{f' version {version}' if version else ''} in "
                         f"{folder} (registered: {known}); {how}")
    if len(cards) > 1:
        versions = ", ".join(f"{name}@{c['version']}" for c in cards)
        raise ModelError(f"several versions of {name!r} in {folder}; name one ({versions})")
    card = cards[0]
    if kind is not None and card.get("kind", "global") != kind:
        raise ModelError(f"{folder / card['file']}: {name!r} is a {card.get('kind', 'global')}"
                         f" model, not {kind}")
    path = folder / card["file"]
    if not path.is_file() or _sha256(path) != card["weights_sha256"]:
        raise ModelError(f"{path}: missing, or not the file the card was registered with")
    return _entry(card, path)
