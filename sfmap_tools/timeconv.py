"""Times as int64 nanoseconds, from the forms sources give them, never silently wrong.

Seconds as floats (TUM, KITTI ``times.txt``, NMEA) are converted with a range check, so an
``inf`` or a 1e300 in a file is one clear error, not an ``OverflowError``; nanoseconds as text
are parsed exactly (float64 is 256 ns coarse at today's epoch).
"""

from __future__ import annotations

import math
from decimal import Decimal, InvalidOperation

__all__ = ["parse_time_ns", "seconds_to_ns"]

_INT64_MAX = 2 ** 63 - 1


def seconds_to_ns(seconds: float, what: str = "time") -> int:
    """``seconds`` as integer nanoseconds; ``ValueError`` naming ``what`` when it is not a
    finite time that fits int64."""
    if not math.isfinite(seconds) or abs(seconds) * 1e9 > _INT64_MAX:
        raise ValueError(f"{what} {float(seconds)!r} s is not a finite time that fits int64 "
                         "nanoseconds")
    return round(seconds * 1e9)


def parse_time_ns(text: str) -> int:
    """Integer nanoseconds from text, exactly (``1553180224360915899``, or ``1.5e9``)."""
    try:
        return int(text)
    except ValueError:
        pass
    try:
        value = Decimal(text)
    except InvalidOperation:
        raise ValueError(f"time {text!r} is not a number") from None
    if not value.is_finite() or abs(value) > _INT64_MAX:
        raise ValueError(f"time {text!r} does not fit int64 nanoseconds")
    return int(value.to_integral_value())
