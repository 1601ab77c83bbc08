"""One schema system for every file vote-ctrl reads: pydantic v2, strict, unknown keys refused.

- **Sections and records** (the configuration sections, dataset and checkpoint records) are
  pydantic dataclasses (:func:`section`): real frozen dataclasses (``dataclasses.replace``,
  ``asdict`` and ``fields`` work, and ``replace`` validates again), validated on construction.
- **File schemas** (``[robot]`` of robot.toml, ``[task]`` of a task file) are :class:`Schema`
  models, validated from the parsed TOML with :func:`validate`.

Strict means what a user would expect of a configuration file: no string is read as a number,
no number as a boolean, NaN and infinity are refused, an integer is accepted where a float is
expected. One formatter (:func:`problem`) turns the first validation error into the one-line
``file: key: problem`` message users see, naming the dotted key and what was expected, e.g.
``robots/widowx/robot.toml: robot.joints.lower_rad: expected 6 numbers, got 5``.

One TOML reader (:func:`read_toml`, stdlib ``tomllib``) and one writer (:func:`dump_toml`,
``tomli-w``). A field's ``description`` is its documentation: ``vote-ctrl config keys`` and
``config show`` are generated from it; its default lives in the field and nowhere else.
"""

from __future__ import annotations

import dataclasses
import json
import tomllib
import typing
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar

import annotated_types as at
import tomli_w
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationError
from pydantic.dataclasses import dataclass as pydantic_dataclass
from pydantic.dataclasses import is_pydantic_dataclass
from pydantic.fields import FieldInfo

from vote_ctrl.errors import FileError

STRICT = ConfigDict(strict=True, extra="forbid", allow_inf_nan=False, frozen=True)
"""Every schema's validation: strict types, unknown keys refused, no NaN/inf; frozen."""
_DATACLASS = ConfigDict(strict=True, extra="forbid", allow_inf_nan=False)  # (frozen: decorator)

T = TypeVar("T")
M = TypeVar("M", bound="Schema")


class SchemaError(ValueError):
    """A value a section or record refuses; ``key`` (dotted) and ``problem`` as users read
    them. :func:`build` turns it into the caller's FileError naming the source too."""

    def __init__(self, key: str, problem: str) -> None:
        self.key = key
        self.problem = problem
        super().__init__(f"{key}: {problem}" if key else problem)


@typing.dataclass_transform(frozen_default=True, field_specifiers=(Field, dataclasses.field))
def section(prefix: str) -> Callable[[type[T]], type[T]]:
    """Make a class a frozen, strictly validated pydantic dataclass whose construction (and
    ``dataclasses.replace``) raises :class:`SchemaError` naming ``prefix.key``."""

    def wrap(cls: type[T]) -> type[T]:
        out: Any = pydantic_dataclass(frozen=True, config=_DATACLASS)(cls)
        init = out.__init__

        def __init__(self: Any, *args: Any, **kwargs: Any) -> None:
            try:
                init(self, *args, **kwargs)
            except ValidationError as exc:
                key, text = problem(exc, out, prefix, kwargs)
                raise SchemaError(key, text) from None

        __init__.__doc__ = init.__doc__
        out.__init__ = __init__
        out.__schema_prefix__ = prefix
        return out

    return wrap


def fields_of(cls: type) -> dict[str, FieldInfo]:
    """The pydantic fields of a :func:`section` class (type, constraints, description,
    default), in declaration order."""
    if not is_pydantic_dataclass(cls):
        raise TypeError(f"{cls.__name__} is not a schema section")
    return dict(cls.__pydantic_fields__)


class Schema(BaseModel):
    """Base of the file schemas (a table of a TOML file or a JSON record)."""

    model_config = STRICT


# -- common field types -----------------------------------------------------------------------


def _unique(values: list[Any]) -> list[Any]:
    if len(set(values)) != len(values):
        raise ValueError(f"expected no repeated values, got {values}")
    return values


Unique = AfterValidator(_unique)
"""A list without repeats."""
NonEmptyStr = Annotated[str, Field(min_length=1, pattern=r"\S")]
"""A string that is not empty or blank."""
Positive = Annotated[float, Field(gt=0.0)]
NonNegative = Annotated[float, Field(ge=0.0)]
Fraction = Annotated[float, Field(ge=0.0, le=1.0)]
Names = Annotated[list[NonEmptyStr], Field(min_length=1), Unique]
"""A non-empty list of unique names."""


Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]
"""Three numbers (a point or a size, m)."""
ImageSize = Annotated[list[Annotated[int, Field(ge=1)]], Field(min_length=2, max_length=2)]
"""``[height, width]`` of an image, px."""


# -- reading and writing TOML -----------------------------------------------------------------


def display_path(path: Path) -> str:
    """A path as the user would type it: relative to the working directory when inside it."""
    try:
        return str(path.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def read_toml(
    path: Path,
    error: Callable[[str, str, str], Exception] = FileError,
    *,
    source: str | None = None,
) -> dict[str, Any]:
    """Parse a TOML file; a missing file or a syntax error names the file (and the line)."""
    where = source or display_path(path)
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise error(where, "", "file not found") from None
    except IsADirectoryError:
        raise error(where, "", "is a directory, expected a TOML file") from None
    except tomllib.TOMLDecodeError as exc:
        raise error(where, "", f"invalid TOML: {exc}") from None


def read_json(
    path: Path, error: Callable[[str, str, str], Exception] = FileError, *, missing: str = "missing"
) -> dict[str, Any]:
    """Parse a JSON file whose top level is an object; a missing file (``missing`` says
    what that means), unreadable text or another top level names the file."""
    where = str(path)
    if not path.is_file():
        raise error(where, "", missing)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise error(where, "", f"invalid JSON: {exc}") from None
    if not isinstance(data, dict):
        raise error(
            where, "", f"invalid JSON: expected an object at the top level, got {describe(data)}"
        )
    return data


def dump_toml(
    tables: Mapping[str, Mapping[str, Any]], comments: Mapping[str, str] | None = None
) -> str:
    """TOML text of ``{table: {key: value}}`` (tomli-w), with an optional end-of-line comment
    per ``table.key`` (tomli-w writes none, so they are added line by line)."""
    text = tomli_w.dumps({k: dict(v) for k, v in tables.items()})
    if not comments:
        return text
    out, table = [], ""
    for line in text.splitlines():
        stripped = line.strip()
        if stripped.startswith("[") and stripped.endswith("]"):
            table = stripped[1:-1]
        elif "=" in line and table:
            key = line.split("=", 1)[0].strip()
            note = comments.get(f"{table}.{key}")
            if note:
                line = f"{line}  # {note}"
        out.append(line)
    return "\n".join(out) + "\n"


# -- what a field expects ---------------------------------------------------------------------


def _bounds(meta: Sequence[Any]) -> tuple[float | None, bool, float | None, bool]:
    """``(lo, lo_open, hi, hi_open)`` of annotated-types constraints."""
    lo = hi = None
    lo_open = hi_open = False
    for m in meta:
        if not isinstance(m, at.Gt | at.Ge | at.Lt | at.Le | at.Interval):
            continue
        for name in ("gt", "ge", "lt", "le"):
            v = getattr(m, name, None)
            if v is None:
                continue
            if not isinstance(v, int | float):  # annotated-types only asks for comparable
                raise TypeError(f"bound {name}={v!r} is not a number")
            if name in ("gt", "ge"):
                lo, lo_open = float(v), name == "gt"
            else:
                hi, hi_open = float(v), name == "lt"
    return lo, lo_open, hi, hi_open


def _length(meta: Sequence[Any]) -> tuple[int | None, int | None]:
    lo = hi = None
    for m in meta:
        if isinstance(m, at.MinLen):
            lo = m.min_length
        elif isinstance(m, at.MaxLen):
            hi = m.max_length
        elif isinstance(m, at.Len):
            lo, hi = m.min_length, m.max_length
    return lo, hi


def _split(tp: Any) -> tuple[Any, list[Any]]:
    """The bare type and its constraints of ``Annotated[tp, ...]`` (FieldInfo unpacked)."""
    meta: list[Any] = []
    while typing.get_origin(tp) is typing.Annotated:
        args = typing.get_args(tp)
        tp = args[0]
        for a in args[1:]:
            meta.extend(a.metadata if isinstance(a, FieldInfo) else [a])
    return tp, meta


def _g(x: float) -> str:
    return f"{x:g}"


def expected(tp: Any, meta: Sequence[Any] = ()) -> str:
    """Human wording of what a value of type ``tp`` with constraints ``meta`` must be."""
    inner, more = _split(tp)
    meta = [*meta, *more]
    origin = typing.get_origin(inner)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(inner))
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        args = [a for a in typing.get_args(inner) if a is not type(None)]
        return expected(args[0], meta) + " (or nothing)" if len(args) == 1 else "a value"
    if inner is bool:
        return "true or false"
    if inner is str:
        return "a non-empty string" if _length(meta)[0] else "a string"
    if origin in (list, tuple):
        items = typing.get_args(inner)
        plural = _plural(expected(items[0])) if items else "values"
        n_lo, n_hi = _length(meta)
        if n_lo is not None and n_lo == n_hi:
            return f"a list of {n_lo} {plural}"
        return f"a {'non-empty ' if n_lo else ''}list of {plural}"
    if origin is dict or (
        isinstance(inner, type)
        and (issubclass(inner, BaseModel) or dataclasses.is_dataclass(inner))
    ):
        return "a table"
    if inner in (int, float):
        bounds = _range_words(meta)
        if bounds is None:
            return "an integer" if inner is int else "a finite number"
        return f"{'an integer' if inner is int else 'a number'} {bounds}"
    return f"a {getattr(inner, '__name__', inner)}"


def _plural(item: str) -> str:
    """``a number > 0`` -> ``numbers > 0``; ``an integer`` -> ``integers``."""
    for one, many in (
        ("a finite number", "numbers"),
        ("a non-empty string", "non-empty strings"),
        ("a number", "numbers"),
        ("an integer", "integers"),
        ("a string", "strings"),
        ("a table", "tables"),
    ):
        if item.startswith(one):
            return many + item[len(one) :]
    return item


def _scalar(tp: Any) -> str:
    inner, _ = _split(tp)
    if inner is int:
        return "an integer"
    if inner is float:
        return "a finite number"
    return expected(tp)


def describe(value: Any) -> str:
    """The (shortened) repr of ``value``, for 'expected ..., got ...' messages."""
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


# -- validation errors -> "key: problem" -------------------------------------------------------

_RANGE_ERRORS = {"greater_than", "greater_than_equal", "less_than", "less_than_equal"}
_LENGTH_ERRORS = {"too_short", "too_long", "string_too_short", "string_too_long"}


def _is_model(tp: Any) -> bool:
    return isinstance(tp, type) and (issubclass(tp, BaseModel) or dataclasses.is_dataclass(tp))


def _fields(owner: Any) -> dict[str, FieldInfo]:
    return dict(getattr(owner, "__pydantic_fields__", None) or getattr(owner, "model_fields", {}))


def _walk(model: Any, loc: Sequence[str | int]) -> tuple[Any, list[Any], list[str], Any]:
    """Follow ``loc`` through nested models: the innermost field's annotation and
    constraints, the dotted names (list indices dropped) and the model holding that field."""
    owner: Any = model
    holder: Any = model
    tp: Any = Any
    meta: list[Any] = []
    names: list[str] = []
    for part in loc:
        if isinstance(part, int):
            continue
        names.append(part)
        inner = _split(tp)[0]
        if owner is None and typing.get_origin(inner) is dict:  # a key of a free-form table
            value_tp = typing.get_args(inner)[1]
            tp, meta = value_tp, _split(value_tp)[1]
            owner = _split(value_tp)[0] if _is_model(_split(value_tp)[0]) else None
            continue
        holder = owner
        info = _fields(owner).get(part) if owner is not None else None
        if info is None:
            tp, meta, owner = Any, [], None
            continue
        inner, more = _split(info.annotation)
        tp, meta = info.annotation, [*info.metadata, *more]
        args = typing.get_args(inner)
        if _is_model(inner):
            owner = inner
        elif typing.get_origin(inner) is list and args and _is_model(args[0]):
            owner = args[0]
        else:
            owner = None
    return tp, meta, names, holder


def _at(data: Any, loc: Sequence[str | int]) -> Any:
    for part in loc:
        try:
            data = data[part]
        except (KeyError, IndexError, TypeError):
            return None
    return data


def problem(
    exc: ValidationError, model: Any, prefix: str = "", data: Any = None
) -> tuple[str, str]:
    """``(dotted key, problem)`` of the first error of ``exc`` raised validating ``data``
    against ``model`` (``prefix``: the dotted name of the validated table, e.g. ``robot``)."""
    err = exc.errors(include_url=False)[0]
    loc = list(err.get("loc", ()))
    kind = str(err["type"])
    value = err.get("input")
    tp, meta, names, holder = _walk(model, loc)
    key = ".".join([p for p in [prefix, *names] if p])
    if kind in ("missing", "missing_argument", "missing_keyword_argument"):
        return key, "missing required key"
    if kind in ("extra_forbidden", "unexpected_keyword_argument"):
        table = ".".join([p for p in [prefix, *names[:-1]] if p])
        known = ", ".join(sorted(_fields(holder)))
        return key, f"unknown key; [{table}] has: {known}" if table else (
            f"unknown key; known keys: {known}"
        )
    if kind == "value_error":
        return key, str(err.get("msg", "")).removeprefix("Value error, ")
    item = next((i for i, p in enumerate(loc) if isinstance(p, int)), None)
    if item is not None and not _is_model(_split(tp)[0]):  # an element of a list of values
        parent_tp, parent_meta, _, _ = _walk(model, loc[:item])
        whole = _at(data, loc[:item])
        shown = whole if whole is not None else value
        if kind in _RANGE_ERRORS:
            args = typing.get_args(_split(parent_tp)[0])
            inner_meta = _split(args[0])[1] if args else []
            bounds = _range_words(inner_meta) or "in range"
            return key, f"expected every value {bounds}, got {shown!r}"
        return key, f"expected {expected(parent_tp, parent_meta)}, got {describe(shown)}"
    if kind in _LENGTH_ERRORS and isinstance(value, list | tuple):
        n_lo, n_hi = _length(meta)
        args = typing.get_args(_split(tp)[0])
        what = {"a finite number": "numbers", "an integer": "integers"}.get(
            _scalar(args[0]) if args else "", "items"
        )
        if n_lo is not None and n_lo == n_hi:
            return key, f"expected {n_lo} {what}, got {len(value)}"
        got = "an empty list" if not value else f"{len(value)} {what}"
        return key, f"expected {expected(tp, meta)}, got {got}"
    if kind in _RANGE_ERRORS or kind in _LENGTH_ERRORS:
        return key, f"expected {expected(tp, meta)}, got {value!r}"
    return key, f"expected {expected(tp, meta)}, got {describe(value)}"


def _range_words(meta: Sequence[Any]) -> str | None:
    """``in [lo, hi]``, ``>= lo``, ... of the bounds in ``meta`` (None without one)."""
    lo, lo_open, hi, hi_open = _bounds(meta)
    if lo is not None and hi is not None:
        return f"in {'(' if lo_open else '['}{_g(lo)}, {_g(hi)}{')' if hi_open else ']'}"
    if lo is not None:
        return f"{'>' if lo_open else '>='} {_g(lo)}"
    if hi is not None:
        return f"{'<' if hi_open else '<='} {_g(hi)}"
    return None


def validate(
    model: type[M],
    data: Any,
    *,
    source: str,
    prefix: str,
    error: Callable[[str, str, str], Exception] = FileError,
) -> M:
    """``model`` validated from ``data`` (a parsed table); ``error(source, key, problem)`` on
    the first problem."""
    if not isinstance(data, dict):
        raise error(source, prefix, f"expected a table, got {describe(data)}")
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        key, text = problem(exc, model, prefix, data)
        raise error(source, key, text) from None


def build(
    cls: Callable[..., T],
    values: Mapping[str, Any],
    *,
    source: str,
    error: Callable[[str, str, str], Exception] = FileError,
) -> T:
    """``cls(**values)`` for a :func:`section` dataclass; ``error(source, key, problem)``."""
    try:
        return cls(**values)
    except SchemaError as exc:
        raise error(source, exc.key, exc.problem) from None
