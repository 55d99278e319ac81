"""User-supplied ONNX descriptor models: a registry folder of ``.onnx`` files with model cards.

``sfmap models add MODEL.onnx --card CARD.json`` registers a global-descriptor model (an
EigenPlaces, CosPlace or MixVPR export, say) without code changes; ``sfmap describe --model
NAME`` and the localizer then use it through onnxruntime. The card is JSON:

```json
{"name": "eigenplaces", "version": "resnet50-512", "dim": 512,
 "input": {"name": "image", "height": 384, "width": 512, "colour": "RGB",
           "scale": 0.00392156862745098, "mean": [0.485, 0.456, 0.406],
           "std": [0.229, 0.224, 0.225]},
 "output": "descriptor"}
```

The input is NCHW float32: the image resized to ``width x height``, times ``scale``, minus
``mean``, over ``std``. The registry stores the model's SHA-256 as the card's weights digest,
so a map's descriptor set names exactly the file that made it. The folder is
``$SFMAP_MODEL_DIR``, else ``$XDG_CACHE_HOME/sfmap/models`` (``~/.cache/sfmap/models``).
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

__all__ = ["ModelError", "OnnxDescriptor", "add_model", "list_models", "load_model",
           "model_dir"]


class ModelError(ValueError):
    """A model or its card cannot be used; the message names the file and the field."""


def model_dir(override: str | os.PathLike[str] | None = None) -> Path:
    if override is not None:
        return Path(override)
    if os.environ.get("SFMAP_MODEL_DIR"):
        return Path(os.environ["SFMAP_MODEL_DIR"])
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return cache / "sfmap" / "models"


@dataclass(frozen=True)
class OnnxDescriptor:
    """A registered global-descriptor model, run with onnxruntime."""

    card: ModelCard
    path: Path
    input: dict[str, Any]
    output: str

    def __post_init__(self) -> None:
        import onnxruntime

        object.__setattr__(self, "_session", onnxruntime.InferenceSession(
            str(self.path), providers=["CPUExecutionProvider"]))

    def describe(self, image: NDArray[np.uint8]) -> NDArray[np.float32]:
        """The unit-norm descriptor (dim,) of an RGB (or grey) image."""
        spec = self.input
        rgb = image if image.ndim == 3 else cv2.cvtColor(image, cv2.COLOR_GRAY2RGB)
        if spec.get("colour", "RGB") == "BGR":
            rgb = rgb[..., ::-1]
        resized = cv2.resize(rgb, (int(spec["width"]), int(spec["height"])),
                             interpolation=cv2.INTER_AREA).astype(np.float32)
        x = (resized * float(spec.get("scale", 1 / 255)) - np.asarray(spec.get("mean", 0.0),
                                                                     np.float32))
        x = x / np.asarray(spec.get("std", 1.0), np.float32)
        batch = np.ascontiguousarray(x.transpose(2, 0, 1)[None], np.float32)
        out = self._session.run([self.output], {spec["name"]: batch})[0]  # type: ignore[attr-defined]
        vector = np.asarray(out, np.float32).reshape(-1)
        return vector / max(float(np.linalg.norm(vector)), 1e-12)

    def descriptor_set(self, name: str | None = None) -> DescriptorSetInfo:
        return DescriptorSetInfo(name=name or self.card.name, card=self.card)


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
    for key in ("name", "version", "dim", "input", "output"):
        if key not in data:
            raise ModelError(f"{path}: card lacks {key!r}")
    for key in ("name", "height", "width"):
        if key not in data["input"]:
            raise ModelError(f"{path}: card 'input' lacks {key!r}")
    return data


def _entry(data: dict[str, Any], onnx_path: Path) -> OnnxDescriptor:
    card = ModelCard(name=str(data["name"]), version=str(data["version"]), dim=int(data["dim"]),
                     metric=data.get("metric", "cosine"), normalization="l2",
                     preprocessing=dict(data["input"]),
                     weights_sha256=str(data["weights_sha256"]),
                     description=str(data.get("description", "")))
    return OnnxDescriptor(card, onnx_path, dict(data["input"]), str(data["output"]))


def add_model(onnx_path: str | os.PathLike[str], card_path: str | os.PathLike[str],
              directory: str | os.PathLike[str] | None = None, overwrite: bool = False
              ) -> OnnxDescriptor:
    """Check and register a model: it must load, take the card's input and give ``dim``
    values; the card is stored with the file's digest."""
    onnx_path, card_path = Path(onnx_path), Path(card_path)
    if not onnx_path.is_file():
        raise ModelError(f"{onnx_path}: model file not found")
    data = _read_card(card_path)
    digest = _sha256(onnx_path)
    if data.get("weights_sha256") not in (None, "", digest):
        raise ModelError(f"{card_path}: weights_sha256 does not match {onnx_path}")
    data["weights_sha256"] = digest
    try:
        model = _entry(data, onnx_path)
        probe = model.describe(np.zeros((int(data["input"]["height"]),
                                         int(data["input"]["width"]), 3), np.uint8))
    except ModelError:
        raise
    except Exception as exc:  # noqa: BLE001 - onnxruntime raises its own types; named below
        raise ModelError(f"{onnx_path}: does not run with card {card_path} ({exc})") from None
    if probe.shape != (int(data["dim"]),):
        raise ModelError(f"{onnx_path}: gives {probe.shape[0]} values, the card says "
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


def list_models(directory: str | os.PathLike[str] | None = None) -> list[dict[str, Any]]:
    """The registered cards (with their file names)."""
    folder = model_dir(directory)
    if not folder.is_dir():
        return []
    return [json.loads(p.read_text()) for p in sorted(folder.glob("*.json"))]


def load_model(name: str, version: str | None = None,
               directory: str | os.PathLike[str] | None = None) -> OnnxDescriptor:
    """A registered model by name (and version when several are registered)."""
    folder = model_dir(directory)
    cards = [c for c in list_models(folder)
             if c["name"] == name and (version is None or c["version"] == version)]
    if not cards:
        known = ", ".join(f"{c['name']} {c['version']}" for c in list_models(folder)) or "none"
        raise ModelError(f"no model {name!r}{f' version {version}' if version else ''} in "
                         f"{folder} (registered: {known}); add it with sfmap models add")
    if len(cards) > 1:
        raise ModelError(f"several versions of {name!r} in {folder}; name the version")
    card = cards[0]
    path = folder / card["file"]
    if not path.is_file() or _sha256(path) != card["weights_sha256"]:
        raise ModelError(f"{path}: missing, or not the file the card was registered with")
    return _entry(card, path)
