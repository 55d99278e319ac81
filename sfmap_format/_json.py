"""Canonical JSON and typed field parsing shared by the metadata dataclasses."""

from __future__ import annotations

import builtins
import hashlib
import json
import math
import reprlib
from collections import Counter
from collections.abc import Mapping
from typing import Any

from .errors import FormatError

__all__ = ["Fields", "brief", "canonical_json", "sha256_hex"]


_BRIEF = reprlib.Repr()  # keyword arguments need Python 3.12
_BRIEF.maxlevel, _BRIEF.maxlist, _BRIEF.maxdict = 2, 4, 4
_BRIEF.maxstring = _BRIEF.maxother = 60


def brief(value: Any) -> str:
    """A short, safe ``repr`` of an untrusted value for an error message: bounded in length
    and depth whatever its type, size or nesting (never raises)."""
    try:
        return _BRIEF.repr(value)
    except Exception:  # noqa: BLE001 - a message must never fail on the value it names
        return f"<{type(value).__name__}>"


def canonical_json(obj: Any) -> bytes:
    """UTF-8 JSON with sorted keys and no whitespace: the bytes that checksums cover.
    NaN and infinities have no JSON spelling: a :class:`FormatError` (spec CORE-2)."""
    try:
        return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=False,
                          allow_nan=False).encode("utf-8")
    except ValueError as exc:
        raise FormatError(f"metadata is not strict JSON ({exc}): NaN and infinities cannot be "
                          "stored", requirement="CORE-2") from None


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


class Fields:
    """Reads typed fields out of one JSON object and reports the exact location of a problem.

    ``strict`` refuses keys that were not read (spec CORE-4); a reader of a newer minor version
    turns it off so that fields added by that minor are ignored.
    """

    def __init__(self, data: Any, location: str, requirement: str, strict: bool = True) -> None:
        if not isinstance(data, Mapping):
            raise FormatError(f"expected a JSON object, got {type(data).__name__}",
                              requirement=requirement, location=location)
        self.data = data
        self.location = location
        self.requirement = requirement
        self.strict = strict
        self._seen: set[str] = set()

    def error(self, key: str, message: str, requirement: str | None = None) -> FormatError:
        return FormatError(message, requirement=requirement or self.requirement,
                           location=f"{self.location}.{key}")

    def _get(self, key: str, default: Any, required: bool) -> Any:
        self._seen.add(key)
        if key not in self.data:
            if required:
                raise self.error(key, "required field is missing")
            return default
        return self.data[key]

    def str_list(self, key: str, *, required: bool = True, unique: bool = False
                 ) -> list[str]:
        """A list whose items are all strings (distinct ones with ``unique``)."""
        values = self.list(key, required=required)
        for value in values:
            if not isinstance(value, str):
                raise self.error(key, f"expected a list of strings, found {brief(value)}")
        if unique and len(set(values)) != len(values):
            repeated = sorted(name for name, n in Counter(values).items() if n > 1)
            raise self.error(key, f"duplicate entries: {brief(repeated)}")
        return values

    def object(self, key: str, *, required: bool = True) -> dict[str, Any]:
        value = self._get(key, {}, required)
        if not isinstance(value, Mapping):
            raise self.error(key, f"expected an object, got {type(value).__name__}")
        return dict(value)

    def any(self, key: str, default: Any = None) -> Any:
        return self._get(key, default, False)

    # The accessors named after builtins come last, ``str`` and ``bool`` last of all: in the
    # class body, an annotation below a method named ``str`` names that method to a type checker.
    def list(self, key: str, *, required: bool = True) -> list[Any]:
        value = self._get(key, [], required)
        if not isinstance(value, list):
            raise self.error(key, f"expected a list, got {type(value).__name__}")
        return value

    def float(self, key: str, default: float | None = None, *, required: bool = True) -> Any:
        value = self._get(key, default, required and default is None)
        if value is None and not required:
            return None
        if isinstance(value, bool) or not isinstance(value, (int, float)) \
                or not math.isfinite(value):
            raise self.error(key, f"expected a finite number, got {brief(value)}")
        return float(value)

    def int(self, key: str, default: int | None = None, *, required: bool = True,
            minimum: int | None = None, maximum: int | None = None) -> Any:
        value = self._get(key, default, required and default is None)
        if value is None and not required:
            return None
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(key, f"expected an integer, got {brief(value)}")
        if minimum is not None and value < minimum:
            raise self.error(key, f"must be >= {minimum}, got {value}")
        if maximum is not None and value > maximum:
            raise self.error(key, f"must be <= {maximum}, got {value}")
        return value

    def str(self, key: str, default: str | None = None, *, required: bool = True,
            choices: tuple[str, ...] | None = None) -> Any:
        value = self._get(key, default, required and default is None)
        if value is None and not required:
            return None
        if not isinstance(value, str):
            raise self.error(key, f"expected a string, got {brief(value)}")
        if choices is not None and value not in choices:
            raise self.error(key, f"{brief(value)} is not one of {', '.join(choices)}")
        return value

    def bool(self, key: builtins.str, default: bool | None = None) -> Any:
        value = self._get(key, default, default is None)
        if not isinstance(value, bool):
            raise self.error(key, f"expected true or false, got {brief(value)}")
        return value

    def done(self) -> None:
        """Refuse keys that no accessor asked for, when strict."""
        unknown = sorted(set(self.data) - self._seen)
        if unknown and self.strict:
            raise FormatError(f"unknown field(s) {', '.join(unknown)}", requirement="CORE-4",
                              location=self.location)
