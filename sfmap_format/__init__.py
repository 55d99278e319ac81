"""sfmap_format: the sfmap v1 map file format (HDF5 and zip encodings of one logical model).

Conventions, fixed by the spec (``spec/sfmap-v1.md``): poses are ``T_world_cam`` (camera to
world) stored as ``t_world_cam`` and ``q_world_cam`` (w, x, y, z); the world frame is East-North-Up
at the datum origin; depth is metric z-depth in ``depth_unit_m`` counts, 0 = invalid; times are
int64 nanoseconds with a ``time_system``; integer pixel coordinates are pixel centres.
"""

from ._version import __version__
from ._zip import ReadLimits
from .errors import (
                     FormatError,
                     IntegrityError,
                     MapNotFoundError,
                     NewerMinorVersionWarning,
                     NotAnSfmapFileError,
                     SfmapError,
                     SfmapWarning,
                     TargetExistsError,
                     UnsafeContainerError,
                     UnsupportedExtensionError,
                     UnsupportedVersionError,
)
from .manifest import Manifest
from .model import (
                     FORMAT_VERSION,
                     Camera,
                     Datum,
                     DescriptorSetInfo,
                     Extension,
                     Frame,
                     ModelCard,
                     ProvenanceEntry,
                     Session,
)
from .reader import DepthGrid, FrameTable, SfMap, open_map
from .redaction import Redaction, RedactionDetector, RedactionPass
from .validate import Finding, ValidationReport, validate
from .writer import MapWriter

__all__ = [
                     "FORMAT_VERSION",
                     "Camera",
                     "Datum",
                     "DepthGrid",
                     "DescriptorSetInfo",
                     "Extension",
                     "Finding",
                     "FormatError",
                     "Frame",
                     "FrameTable",
                     "IntegrityError",
                     "Manifest",
                     "MapNotFoundError",
                     "MapWriter",
                     "ModelCard",
                     "NewerMinorVersionWarning",
                     "NotAnSfmapFileError",
                     "ProvenanceEntry",
                     "ReadLimits",
                     "Redaction",
                     "RedactionDetector",
                     "RedactionPass",
                     "Session",
                     "SfMap",
                     "SfmapError",
                     "SfmapWarning",
                     "TargetExistsError",
                     "UnsafeContainerError",
                     "UnsupportedExtensionError",
                     "UnsupportedVersionError",
                     "ValidationReport",
                     "__version__",
                     "open_map",
                     "validate",
]
