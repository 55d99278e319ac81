"""Options several ``sfmap`` commands share, declared once (and the helper that turns the
image options into :class:`~sfmap_tools.common.recode.RecodeOptions`). Nothing here imports
the format library: ``sfmap --help`` and the launcher's signal set-up stay fast."""

from __future__ import annotations

from typing import Annotated, Any

import typer

from .common import EXIT_USAGE, fail

OVERWRITE = Annotated[bool, typer.Option(help="Replace OUTPUT if it exists.")]
MAX_SIDE = Annotated[int | None, typer.Option(help="Store images with this longest side, "
                                                   "pixels (never up), as sfmap recode.",
                                              min=16)]
QUALITY = Annotated[int | None, typer.Option(help="Quality of re-encoded images in their "
                                                  "codec.", min=1, max=100)]
CODEC = Annotated[str | None, typer.Option(help="Store images as jpeg, webp or avif (spec "
                                                "IMG-4; readers before format 1.4 decode "
                                                "JPEG only).")]
GREY = Annotated[bool, typer.Option(help="Store greyscale images.")]
FOR_DEVICES = Annotated[bool, typer.Option("--for-devices", help="Images as sfmap recode "
                                                                 "--for-devices (512 px, JPEG "
                                                                 "q40 or --codec's setting).")]
REDACT = Annotated[str | None, typer.Option(
    "--redact", metavar="CLASSES", help="Replace faces and/or licence plates in every stored "
                                        "image before encoding: faces, plates or faces,plates "
                                        "(spec REDACT; needs deface's CenterFace weights for "
                                        "faces, see docs/redaction.md).")]
REDACT_METHOD = Annotated[str, typer.Option(help="How --redact replaces a region: blur or "
                                                 "fill (its mean colour).")]
JSON = Annotated[bool, typer.Option("--json", help="Print the result as JSON.")]
WORKERS = Annotated[int, typer.Option(help="Tile sets: tile tasks in parallel on Dask's local "
                                           "process scheduler (1: in this process).", min=1)]
SCHEDULER = Annotated[str | None, typer.Option(
    envvar="DASK_SCHEDULER_ADDRESS", help="Tile sets: run tile tasks on this dask.distributed "
                                          "scheduler (tcp://HOST:8786).")]
#: The localizer's local-feature settings (sfmap localize, sfmap serve).
FEATURE_SCALE = Annotated[float, typer.Option(help="Extract local features from the image "
                                                   "scaled by this (1: full size; never below "
                                                   "384 px).", min=0.1, max=1.0)]
SIFT_CONTRAST = Annotated[float, typer.Option(help="SIFT's contrast threshold: lower (0.02) "
                                                   "finds features in small, weakly textured "
                                                   "photos.", min=0.001, max=0.2)]
RATIO = Annotated[float, typer.Option(help="SIFT's ratio test (higher keeps more matches).",
                                      min=0.1, max=1.0)]
WEAK_TEXTURE = Annotated[int, typer.Option(help="A query without odometry that gives no pose "
                                                "and fewer local features than this is "
                                                "matched again, extracted at full size (SIFT: "
                                                "contrast 0.02); 0: never.", min=0)]


def redact_options(redact: str | None, method: str = "blur") -> Any:
    """The ``RedactOptions`` of ``--redact`` / ``--redact-method``, or None without
    ``--redact``."""
    if redact is None:
        return None
    from sfmap_tools.redact import RedactOptions, parse_classes

    try:
        return RedactOptions(classes=parse_classes(redact), method=method)
    except ValueError as exc:
        raise fail(str(exc), EXIT_USAGE) from None


def image_options(max_side: int | None, quality: int | None, grey: bool, for_devices: bool,
                  codec: str | None = None, redact: str | None = None,
                  redact_method: str = "blur") -> Any:
    """The ``RecodeOptions`` of the image options, or None when none is given."""
    from sfmap_tools.common.recode import RecodeOptions

    if (max_side is None and quality is None and not (grey or for_devices) and codec is None
            and redact is None):
        return None
    try:
        options = RecodeOptions(max_side=max_side, quality=quality, grey=grey, codec=codec,
                                redact=redact_options(redact, redact_method))
        return options.with_device_defaults() if for_devices else options
    except ValueError as exc:
        raise fail(str(exc), EXIT_USAGE) from None


