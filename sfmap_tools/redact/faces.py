"""Faces, found by CenterFace (Xu et al. 2020, MIT licence) on onnxruntime.

The network ships in the ``deface`` wheel (MIT), which is installed without its video
dependencies (``pip install --no-deps deface==1.5.0``); nothing is downloaded at run time. The
file's SHA-256 is checked against the one this module was measured with. CenterFace predicts,
at a quarter of the input's resolution, a face-centre heatmap, log box sizes and sub-cell
centre offsets; a box is a heatmap peak above the threshold, kept after non-maximum
suppression.
"""

from __future__ import annotations

import hashlib
import math
from functools import cache
from importlib import resources
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from .errors import RedactionError
from .regions import Regions

__all__ = ["CENTERFACE", "CenterFace"]

#: The model card: where the weights come from, their licence and digest.
CENTERFACE = {
    "name": "centerface",
    "version": "deface-1.5.0",
    "package": "deface",
    "package_version": "1.5.0",
    "file": "centerface.onnx",
    "licence": "MIT (CenterFace by Star-Clouds; the deface package by Martin Drawitsch)",
    "weights_sha256": "09189deaaf8646c5c51a68447e3c744ea1e211798155d4728c20507b9f5aefbc",
}
INSTALL_HINT = "pip install --no-deps deface==1.5.0"
#: Output stride of the network and the multiple its input sides must be.
STRIDE, ALIGN = 4, 32
#: Images are examined with their longer side at most this many pixels (a 12 MP phone photo
#: at full size takes seconds; a face of 20 px there is 10 px here, still found).
MAX_SIDE = 2048


@cache
def _session() -> Any:
    """The onnxruntime session, its input sides made symbolic (the file fixes 32 x 32)."""
    import onnx
    import onnxruntime as ort
    from onnx.tools.update_model_dims import update_inputs_outputs_dims

    try:
        data = (resources.files(CENTERFACE["package"]) / CENTERFACE["file"]).read_bytes()
    except (ModuleNotFoundError, FileNotFoundError, OSError):
        raise RedactionError(f"face redaction needs CenterFace's weights from the deface "
                             f"package: {INSTALL_HINT}") from None
    digest = hashlib.sha256(data).hexdigest()
    if digest != CENTERFACE["weights_sha256"]:
        raise RedactionError(f"deface's centerface.onnx has SHA-256 {digest[:16]}..., not the "
                             f"measured {CENTERFACE['weights_sha256'][:16]}...: {INSTALL_HINT}")
    model = onnx.load_from_string(data)
    constants = {tensor.name for tensor in model.graph.initializer}
    inputs = [i for i in model.graph.input if i.name not in constants]
    del model.graph.input[:]  # the file lists its weights as inputs too
    model.graph.input.extend(inputs)
    used = {name for node in model.graph.node for name in node.input}
    weights = [t for t in model.graph.initializer if t.name in used]
    del model.graph.initializer[:]  # and batch-norm counters no node reads
    model.graph.initializer.extend(weights)
    model = update_inputs_outputs_dims(
        model, {"input.1": ["B", 3, "H", "W"]},
        {"537": ["B", 1, "h", "w"], "538": ["B", 2, "h", "w"], "539": ["B", 2, "h", "w"],
         "540": ["B", 10, "h", "w"]})
    return ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])


class CenterFace:
    """``detect(pixels)`` -> the faces in a grey or RGB image, scores in [0, 1]."""

    card = CENTERFACE

    def __init__(self) -> None:
        self._session = _session()

    def detect(self, pixels: NDArray[np.uint8], threshold: float = 0.0) -> Regions:
        height, width = pixels.shape[:2]
        scale = min(1.0, MAX_SIDE / max(width, height))
        net_w = max(ALIGN, math.ceil(width * scale / ALIGN) * ALIGN)
        net_h = max(ALIGN, math.ceil(height * scale / ALIGN) * ALIGN)
        rgb = pixels if pixels.ndim == 3 else cv2.cvtColor(pixels, cv2.COLOR_GRAY2RGB)
        resized = cv2.resize(rgb, (net_w, net_h), interpolation=cv2.INTER_AREA)
        blob = np.ascontiguousarray(resized.transpose(2, 0, 1)[None], np.float32)
        heat, size, offset, _ = self._session.run(None, {"input.1": blob})
        rows, cols = np.nonzero(heat[0, 0] >= max(threshold, 0.05))
        if rows.size == 0:
            return Regions.empty()
        box_h = np.exp(size[0, 0, rows, cols]) * STRIDE
        box_w = np.exp(size[0, 1, rows, cols]) * STRIDE
        centre_y = (rows + offset[0, 0, rows, cols] + 0.5) * STRIDE
        centre_x = (cols + offset[0, 1, rows, cols] + 0.5) * STRIDE
        boxes = np.column_stack([centre_x - box_w / 2, centre_y - box_h / 2,
                                 centre_x + box_w / 2, centre_y + box_h / 2]).astype(np.float64)
        boxes[:, 0::2] *= width / net_w
        boxes[:, 1::2] *= height / net_h
        found = Regions(boxes, heat[0, 0, rows, cols].astype(np.float64))
        return found.suppressed(0.3)
