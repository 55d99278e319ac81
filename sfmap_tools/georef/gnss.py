"""GNSS fixes: read them from CSV, NMEA logs or image EXIF into one array type.

A :class:`GnssFixes` holds N fixes as columns: time (int64 ns, UTC), latitude, longitude,
ellipsoidal height and 1-sigma horizontal / vertical standard deviations in metres. Fixes
without a time (EXIF photos without a date) carry ``names`` instead, and are associated to
frames by image name.
"""

from __future__ import annotations

import calendar
import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from ..common.errors import ToolError
from ..common.timeconv import parse_time_ns, seconds_to_ns

__all__ = ["GnssFixes", "GnssReadError", "fixes_from_exif", "read_fixes"]

#: Sigma assumed for a fix whose source gives none (consumer-grade GNSS), metres.
DEFAULT_SIGMA_H_M = 5.0
DEFAULT_SIGMA_V_M = 10.0
#: CSV header names accepted for each column (case-insensitive).
CSV_COLUMNS = {
    "time": ("time_s", "timestamp_s", "time"),
    "time_ns": ("time_ns", "timestamp_ns"),
    "lat": ("lat_deg", "latitude", "lat"),
    "lon": ("lon_deg", "longitude", "lon"),
    "height": ("height_m", "alt_m", "altitude", "height", "h"),
    "sigma_h": ("sigma_h_m", "sigma_h"),
    "sigma_v": ("sigma_v_m", "sigma_v"),
    "name": ("name", "image"),
}


class GnssReadError(ToolError):
    """A fix file cannot be read; the message names the file and line."""


@dataclass(frozen=True)
class GnssFixes:
    time_ns: NDArray[np.int64]
    lat_deg: NDArray[np.float64]
    lon_deg: NDArray[np.float64]
    height_m: NDArray[np.float64]
    sigma_h_m: NDArray[np.float64]
    sigma_v_m: NDArray[np.float64]
    #: Image names the fixes belong to (EXIF), or None for timed fixes.
    names: tuple[str, ...] | None = None
    source: str = ""

    def __len__(self) -> int:
        return len(self.lat_deg)

    def subset(self, keep: NDArray[np.bool_]) -> GnssFixes:
        names = None if self.names is None else tuple(np.asarray(self.names, object)[keep])
        return GnssFixes(self.time_ns[keep], self.lat_deg[keep], self.lon_deg[keep],
                         self.height_m[keep], self.sigma_h_m[keep], self.sigma_v_m[keep],
                         names, self.source)

    @classmethod
    def from_columns(cls, time_ns, lat, lon, height, sigma_h=None, sigma_v=None,
                     names=None, source: str = "") -> GnssFixes:
        n = len(lat)
        sigma_h = np.full(n, DEFAULT_SIGMA_H_M) if sigma_h is None else sigma_h
        sigma_v = np.full(n, DEFAULT_SIGMA_V_M) if sigma_v is None else sigma_v
        return cls(np.asarray(time_ns, np.int64), np.asarray(lat, float), np.asarray(lon, float),
                   np.asarray(height, float), np.asarray(sigma_h, float),
                   np.asarray(sigma_v, float), None if names is None else tuple(names), source)


def read_fixes(path: str | Path) -> GnssFixes:
    """Fixes from a CSV (header row, columns as :data:`CSV_COLUMNS`) or an NMEA log (``.nmea``,
    GGA positions with the date from RMC and sigmas from GST)."""
    path = Path(path)
    if not path.is_file():
        raise GnssReadError(f"{path}: GNSS file not found")
    text = path.read_text(encoding="ascii", errors="replace")
    head = text.splitlines()[:5]
    is_nmea = path.suffix.lower() == ".nmea" or any(line.startswith("$") for line in head)
    fixes = _read_nmea(path, text) if is_nmea else _read_csv(path, text)
    if len(fixes) == 0:
        raise GnssReadError(f"{path}: no usable GNSS fix")
    return fixes


def _read_csv(path: Path, text: str) -> GnssFixes:
    rows = list(csv.reader(line for line in text.splitlines() if line.strip()
                           and not line.lstrip().startswith("#")))
    if not rows:
        raise GnssReadError(f"{path}: empty GNSS file")
    header = [h.strip().lower() for h in rows[0]]
    index = {key: next((header.index(a) for a in names if a in header), None)
             for key, names in CSV_COLUMNS.items()}
    missing = [k for k in ("lat", "lon", "height") if index[k] is None]
    if missing or (index["time"] is None and index["time_ns"] is None and index["name"] is None):
        raise GnssReadError(f"{path}: header needs time_s (or time_ns or name), lat_deg, lon_deg "
                            f"and height_m; found {', '.join(header)}")
    columns: dict[str, list] = {k: [] for k in CSV_COLUMNS}
    for number, row in enumerate(rows[1:], start=2):
        try:
            for key, col in index.items():
                if col is None:
                    continue
                value = row[col].strip()
                columns[key].append(value if key == "name" else
                                    parse_time_ns(value) if key == "time_ns" else float(value))
        except (ValueError, IndexError):
            raise GnssReadError(f"{path}:{number}: expected numbers in columns "
                                f"{', '.join(header)}") from None
    if index["time_ns"] is not None:
        times = np.asarray(columns["time_ns"], dtype=np.int64)
    elif index["time"] is not None:
        try:
            times = np.array([seconds_to_ns(t, "fix time") for t in columns["time"]], np.int64)
        except ValueError as exc:
            raise GnssReadError(f"{path}: {exc}") from None
    else:
        times = np.zeros(len(columns["lat"]), np.int64)
    return GnssFixes.from_columns(
        times, columns["lat"], columns["lon"], columns["height"],
        columns["sigma_h"] or None, columns["sigma_v"] or None,
        columns["name"] if index["time"] is None and index["time_ns"] is None else None,
        str(path))


def _nmea_ok(sentence: str) -> bool:
    body, _, checksum = sentence.strip().lstrip("$").partition("*")
    value = 0
    for char in body:
        value ^= ord(char)
    return checksum[:2].upper() == f"{value:02X}"


def _nmea_degrees(value: str, hemisphere: str) -> float:
    raw = float(value)
    degrees = math.floor(raw / 100)
    out = degrees + (raw - degrees * 100) / 60
    return -out if hemisphere in ("S", "W") else out


def _read_nmea(path: Path, text: str) -> GnssFixes:
    """GGA fixes (quality > 0), UTC from the most recent RMC date, sigmas from GST."""
    date: tuple[int, int, int] | None = None
    first_date: tuple[int, int, int] | None = None
    sigmas: dict[str, tuple[float, float]] = {}
    pending: list[tuple[str, float, float, float, tuple[int, int, int] | None]] = []
    for number, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line.startswith("$") or "*" not in line or not _nmea_ok(line):
            continue
        fields = line[1:].split("*")[0].split(",")
        kind = fields[0][2:]
        try:
            if kind == "RMC" and len(fields) > 9 and fields[9]:
                d = fields[9]
                date = (2000 + int(d[4:6]), int(d[2:4]), int(d[0:2]))
                first_date = first_date or date
            elif kind == "GST" and len(fields) > 8 and fields[6] and fields[7] and fields[8]:
                sigmas[fields[1]] = (math.hypot(float(fields[6]), float(fields[7])),
                                     float(fields[8]))
            elif kind == "GGA" and len(fields) > 11 and fields[6] not in ("", "0") and fields[2]:
                ellipsoidal = float(fields[9]) + float(fields[11] or 0.0)  # MSL + geoid
                pending.append((fields[1], _nmea_degrees(fields[2], fields[3]),
                                _nmea_degrees(fields[4], fields[5]), ellipsoidal, date))
        except ValueError:
            raise GnssReadError(f"{path}:{number}: malformed {kind} sentence") from None
    if pending and first_date is None:
        raise GnssReadError(f"{path}: no RMC sentence with a date; cannot time the GGA fixes")
    times, lat, lon, height, sigma_h, sigma_v = [], [], [], [], [], []
    for clock, la, lo, h, seen_date in pending:
        day = seen_date or first_date  # fixes before the first RMC take its date
        assert day is not None
        seconds = calendar.timegm((*day, int(clock[0:2]), int(clock[2:4]), 0)) + float(clock[4:])
        try:
            times.append(seconds_to_ns(seconds, "fix time"))
        except ValueError as exc:
            raise GnssReadError(f"{path}: {exc}") from None
        lat.append(la)
        lon.append(lo)
        height.append(h)
        sh, sv = sigmas.get(clock, (DEFAULT_SIGMA_H_M, DEFAULT_SIGMA_V_M))
        sigma_h.append(sh)
        sigma_v.append(sv)
    return GnssFixes.from_columns(times, lat, lon, height, sigma_h, sigma_v, source=str(path))


def fixes_from_exif(images: list[Path], default_sigma_m: float = DEFAULT_SIGMA_H_M) -> GnssFixes:
    """Fixes from the EXIF GPS tags of photos (named by file stem); photos without GPS are left
    out. The horizontal sigma is EXIF GPSHPositioningError, else GPSDOP x 1 m, else the default;
    EXIF altitude is taken as ellipsoidal height (phones rarely say which)."""
    from PIL import Image

    names, lat, lon, height, sigma = [], [], [], [], []
    for path in images:
        try:
            with Image.open(path) as image:
                gps = image.getexif().get_ifd(0x8825)
        except OSError:
            continue
        if 2 not in gps or 4 not in gps:
            continue
        names.append(path.stem)
        lat.append(_dms(gps[2]) * (-1 if gps.get(1) == "S" else 1))
        lon.append(_dms(gps[4]) * (-1 if gps.get(3) == "W" else 1))
        height.append(float(gps.get(6, 0.0)) * (-1 if gps.get(5) == 1 else 1))
        sigma.append(float(gps.get(31) or gps.get(11) or default_sigma_m))
    sigma_arr = np.asarray(sigma, float)
    return GnssFixes.from_columns(np.zeros(len(names), np.int64), lat, lon, height, sigma_arr,
                                  2 * sigma_arr, names, "EXIF")


def _dms(value) -> float:
    d, m, s = (float(v) for v in value)
    return d + m / 60 + s / 3600
