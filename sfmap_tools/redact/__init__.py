"""Redaction of faces and licence plates before an image is stored (spec REDACT).

:class:`Redactor` detects the classes :class:`RedactOptions` names (faces with CenterFace on
onnxruntime, plates by their texture), replaces each region and its margin by a blur or a
flat fill, and returns the counts a map records per frame; ``record()`` is the record
its manifest keeps. ``sfmap build / recode / merge / sparsify / tile --redact faces,plates``
use it through :class:`sfmap_tools.common.recode.RecodeOptions`.
"""

from .errors import RedactionError
from .redactor import DEFAULT_THRESHOLDS, RedactOptions, Redactor, parse_classes
from .regions import Regions, covered_share, replace_regions

__all__ = ["DEFAULT_THRESHOLDS", "RedactOptions", "RedactionError", "Redactor", "Regions",
           "covered_share", "parse_classes", "replace_regions"]
