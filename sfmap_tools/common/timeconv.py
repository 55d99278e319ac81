"""Times as int64 nanoseconds, from the forms sources give them, never silently wrong.

Seconds (TUM, KITTI ``times.txt``, NMEA, ``images.txt``) are converted exactly as the decimal
the file wrote, with a range check, so an ``inf`` or a 1e300 in a file is one clear error, not
an ``OverflowError``; nanoseconds as text are parsed exactly (float64 is 256 ns coarse at
today's epoch).
"""

from __future__ import annotations

import math
from datetime import datetime, timezone
from decimal import Decimal, InvalidOperation

__all__ = ["parse_time_ns", "seconds_to_ns", "utc_to_system_ns"]

_INT64_MAX = 2 ** 63 - 1


def seconds_to_ns(seconds: float | str, what: str = "time") -> int:
    """``seconds`` as integer nanoseconds; ``ValueError`` naming ``what`` when it is not a
    finite time that fits int64.

    Exact for the decimal a file wrote: text is parsed as a decimal, and a float by its
    shortest repr (``1581973094.618`` is 1581973094618000000 ns, where ``seconds * 1e9`` in
    float64 gives ...618000128)."""
    if isinstance(seconds, str):
        try:
            value = Decimal(seconds.strip())
        except InvalidOperation:
            raise ValueError(f"{what} {seconds!r} is not a number of seconds") from None
        finite = value.is_finite()
    else:
        finite = math.isfinite(seconds)
        value = Decimal(repr(float(seconds))) if finite else Decimal(0)
    if not finite or abs(value) * 10**9 > _INT64_MAX:
        shown = seconds if isinstance(seconds, str) else float(seconds)
        raise ValueError(f"{what} {shown!r} s is not a finite time that fits int64 "
                         "nanoseconds")
    return int((value * 10**9).to_integral_value())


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


#: TAI - UTC in seconds from each date on (IERS Bulletin C), since the GPS epoch.
_LEAP_SECONDS = ((1980, 1, 1, 19), (1981, 7, 1, 20), (1982, 7, 1, 21), (1983, 7, 1, 22),
                 (1985, 7, 1, 23), (1988, 1, 1, 24), (1990, 1, 1, 25), (1991, 1, 1, 26),
                 (1992, 7, 1, 27), (1993, 7, 1, 28), (1994, 7, 1, 29), (1996, 1, 1, 30),
                 (1997, 7, 1, 31), (1999, 1, 1, 32), (2006, 1, 1, 33), (2009, 1, 1, 34),
                 (2012, 7, 1, 35), (2015, 7, 1, 36), (2017, 1, 1, 37))
_EPOCHS = {"UTC": datetime(1970, 1, 1, tzinfo=timezone.utc),
           "GPS": datetime(1980, 1, 6, tzinfo=timezone.utc),
           "TAI": datetime(1958, 1, 1, tzinfo=timezone.utc)}


def _ns_between(start: datetime, end: datetime) -> int:
    delta = end - start
    return (delta.days * 86_400 + delta.seconds) * 10**9 + delta.microseconds * 1000


def utc_to_system_ns(moment: datetime, time_system: str) -> int:
    """A UTC instant as a timestamp of ``time_system`` (spec TIME-2: nanoseconds since the
    system's epoch; GPS and TAI count leap seconds). ``ValueError`` for ``unknown`` (such
    times have no epoch) and for instants before 1980 in GPS or TAI."""
    if time_system not in _EPOCHS:
        raise ValueError(f"times in the {time_system!r} time system cannot be compared with a "
                         "calendar time; give nanoseconds as stored")
    if moment.tzinfo is None:
        raise ValueError("the calendar time needs a time zone (UTC)")
    ns = _ns_between(_EPOCHS[time_system], moment)
    if time_system == "UTC":
        return ns
    if moment < datetime(1980, 1, 1, tzinfo=timezone.utc):
        raise ValueError(f"{moment.isoformat()} is before the leap-second table (1980)")
    tai_minus_utc = [s for y, m, d, s in _LEAP_SECONDS
                     if moment >= datetime(y, m, d, tzinfo=timezone.utc)][-1]
    return ns + (tai_minus_utc - (19 if time_system == "GPS" else 0)) * 10**9
