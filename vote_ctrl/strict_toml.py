"""Read a parsed TOML table strictly: typed getters, and unknown keys are an error.

:class:`StrictTable` wraps one table of a parsed TOML document (from :mod:`tomllib`). Each getter
checks the type and range of one key and marks the key used; :meth:`StrictTable.finish` then
rejects any key that no getter asked for. Errors name the file, the dotted key
(``robot.joints.lower_rad``) and the problem; the exception type comes from the caller, as an
``error`` factory called with ``(source, key, problem)``, e.g. an exception class such as
:class:`vote_ctrl.sim.tasks.TaskError`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

ErrorFactory = Callable[[str, str, str], Exception]
"""Builds the exception to raise from ``(source, dotted key, problem)``."""


def is_number(value: Any) -> bool:
    """True for a TOML integer or float (``bool`` is not a number here)."""
    return isinstance(value, int | float) and not isinstance(value, bool)


def describe(value: Any) -> str:
    """Type name and (shortened) repr of ``value``, for 'expected ..., got ...' messages."""
    text = repr(value)
    if len(text) > 60:
        text = text[:57] + "..."
    return f"{type(value).__name__} {text}"


class StrictTable:
    """A TOML table read strictly: typed getters; ``finish()`` rejects unknown keys.

    Args:
        data: the table's entries.
        source: the file it came from (first part of every error).
        prefix: the table's dotted key (``robot``, ``task.cubes``); keys are reported under it.
        error: the exception factory, called with ``(source, dotted key, problem)``.

    Every getter raises the factory's exception, naming ``prefix.name``, when the key is
    missing (unless the getter says it is optional) or its value has the wrong type or range.
    """

    def __init__(
        self, data: Mapping[str, Any], source: str, prefix: str, error: ErrorFactory
    ) -> None:
        self._data = data
        self._source = source
        self._prefix = prefix
        self._error = error
        self._used: set[str] = set()

    # -- keys and errors ------------------------------------------------------------------------

    def key(self, name: str) -> str:
        """The dotted key of entry ``name`` (``prefix.name``)."""
        return f"{self._prefix}.{name}"

    def error(self, name: str, problem: str) -> Exception:
        """The exception (from the factory) naming this file, entry ``name`` and ``problem``."""
        return self._error(self._source, self.key(name), problem)

    def has(self, name: str) -> bool:
        """True when the table holds ``name`` (does not mark it used)."""
        return name in self._data

    def _get(self, name: str, required: bool = True) -> Any:
        self._used.add(name)
        if name not in self._data:
            if required:
                raise self.error(name, "missing required key")
            return None
        return self._data[name]

    # -- getters --------------------------------------------------------------------------------

    def table(self, name: str) -> StrictTable:
        """The required sub-table ``name``, read with the same source and error factory."""
        value = self._get(name)
        if not isinstance(value, dict):
            raise self.error(name, f"expected a table, got {describe(value)}")
        return StrictTable(value, self._source, self.key(name), self._error)

    def string(self, name: str, *, blank_ok: bool = False) -> str:
        """A required non-empty string.

        A whitespace-only string is rejected unless ``blank_ok`` (then only ``""`` is).
        """
        value = self._get(name)
        return self._check_string(name, value, blank_ok)

    def optional_string(self, name: str, *, blank_ok: bool = False) -> str | None:
        """Like :meth:`string`, but None when the key is absent."""
        value = self._get(name, required=False)
        if value is None:
            return None
        return self._check_string(name, value, blank_ok)

    def _check_string(self, name: str, value: Any, blank_ok: bool) -> str:
        if not isinstance(value, str) or not (value if blank_ok else value.strip()):
            raise self.error(name, f"expected a non-empty string, got {describe(value)}")
        return value

    def strings(self, name: str) -> tuple[str, ...]:
        """A required non-empty list of non-blank strings (duplicates allowed)."""
        value = self._get(name)
        if (
            not isinstance(value, list)
            or not value
            or not all(isinstance(v, str) and v.strip() for v in value)
        ):
            raise self.error(
                name, f"expected a non-empty list of non-empty strings, got {describe(value)}"
            )
        return tuple(value)

    def names(self, name: str, count: int | None = None) -> tuple[str, ...]:
        """A required non-empty list of unique non-empty strings; ``count`` long if given."""
        value = self._get(name)
        if not isinstance(value, list) or not all(isinstance(v, str) and v for v in value):
            raise self.error(name, f"expected a list of non-empty strings, got {describe(value)}")
        if not value:
            raise self.error(name, "expected at least one name")
        if count is not None and len(value) != count:
            raise self.error(name, f"expected {count} names, got {len(value)}")
        if len(set(value)) != len(value):
            raise self.error(name, f"names must be unique, got {value}")
        return tuple(value)

    def boolean(self, name: str) -> bool:
        """A required ``true`` or ``false``."""
        value = self._get(name)
        if not isinstance(value, bool):
            raise self.error(name, f"expected true or false, got {describe(value)}")
        return value

    def number(
        self,
        name: str,
        *,
        lo: float | None = None,
        hi: float | None = None,
        positive: bool = False,
    ) -> float:
        """A required finite number (integer or float), as float.

        ``positive``: must be > 0. ``lo``/``hi``: inclusive bounds (None: unbounded).
        """
        value = self._get(name)
        if not is_number(value) or not math.isfinite(value):
            raise self.error(name, f"expected a finite number, got {describe(value)}")
        number = float(value)
        if positive and number <= 0.0:
            raise self.error(name, f"expected a number > 0, got {number}")
        if (lo is not None and number < lo) or (hi is not None and number > hi):
            raise self.error(name, f"expected a number in [{lo}, {hi}], got {number}")
        return number

    def integer(self, name: str, *, lo: int, hi: int) -> int:
        """A required integer in the inclusive range ``[lo, hi]`` (a float or bool is not)."""
        value = self._get(name)
        if not isinstance(value, int) or isinstance(value, bool):
            raise self.error(name, f"expected an integer, got {describe(value)}")
        if not lo <= value <= hi:
            raise self.error(name, f"expected an integer in [{lo}, {hi}], got {value}")
        return value

    def numbers(
        self,
        name: str,
        count: int,
        *,
        lo: float | None = None,
        hi: float | None = None,
        positive: bool = False,
    ) -> tuple[float, ...]:
        """A required list of exactly ``count`` finite numbers, as floats.

        ``positive``: every value must be > 0. ``lo``/``hi``: inclusive bounds on every value.
        """
        value = self._get(name)
        if not isinstance(value, list) or not all(is_number(v) and math.isfinite(v) for v in value):
            raise self.error(
                name, f"expected a list of {count} finite numbers, got {describe(value)}"
            )
        if len(value) != count:
            raise self.error(name, f"expected {count} numbers, got {len(value)}")
        if positive and any(v <= 0 for v in value):
            raise self.error(name, f"expected every value > 0, got {value}")
        out = tuple(float(v) for v in value)
        if any((lo is not None and v < lo) or (hi is not None and v > hi) for v in out):
            raise self.error(name, f"expected every value in [{lo}, {hi}], got {list(out)}")
        return out

    def interval(self, name: str) -> tuple[float, float]:
        """A required closed range ``[lo, hi]`` of finite numbers with ``lo <= hi``."""
        lo, hi = self.numbers(name, 2)
        if lo > hi:
            raise self.error(name, f"expected [lo, hi] with lo <= hi, got [{lo}, {hi}]")
        return lo, hi

    def items(self) -> list[tuple[str, Any]]:
        """All entries, marking them used (for free-form tables such as poses or a palette)."""
        self._used.update(self._data)
        return list(self._data.items())

    def finish(self) -> None:
        """Raise for the first (sorted) key that no getter read, listing the keys read."""
        unknown = sorted(set(self._data) - self._used)
        if unknown:
            known = ", ".join(sorted(self._used))
            raise self.error(unknown[0], f"unknown key (known keys: {known})")
