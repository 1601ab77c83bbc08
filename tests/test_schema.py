"""The one schema system: strict validation and the 'file: key: problem' wording."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Annotated, Literal

import pytest
from pydantic import Field

from vote_ctrl.errors import FileError
from vote_ctrl.schema import (
    Names,
    NonEmptyStr,
    Positive,
    Schema,
    SchemaError,
    Vec3,
    dump_toml,
    read_toml,
    section,
    validate,
)


class Inner(Schema):
    lo_m: Vec3
    gains: list[Annotated[float, Field(ge=0.0, le=1.0)]] = Field(default_factory=list)


class Table(Schema):
    name: NonEmptyStr
    mode: Literal["a", "b"] = "a"
    count: Annotated[int, Field(ge=1, le=10)] = 1
    rate_hz: Positive = 5.0
    flag: bool = False
    names: Names = Field(default_factory=lambda: ["x"])
    box: Inner
    free: dict[str, Annotated[list[float], Field(min_length=2, max_length=2)]] = Field(
        default_factory=dict
    )


def problem(data: dict) -> str:  # type: ignore[type-arg]
    with pytest.raises(FileError) as info:
        validate(Table, data, source="f.toml", prefix="t")
    assert info.value.source == "f.toml"
    return f"{info.value.key}: {info.value.problem}"


GOOD = {"name": "n", "box": {"lo_m": [0, 0, 0]}}


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (
            {"colour": 1},
            "t.colour: unknown key; [t] has: box, count, flag, free, mode, name, names, rate_hz",
        ),
        ({"box": {"lo_m": [0, 0, 0], "x": 1}}, "t.box.x: unknown key; [t.box] has: gains, lo_m"),
        ({"name": "   "}, "t.name: expected a non-empty string, got '   '"),
        ({"name": 3}, "t.name: expected a non-empty string, got 3"),
        ({"mode": "c"}, "t.mode: expected one of 'a', 'b', got 'c'"),
        ({"count": 0}, "t.count: expected an integer in [1, 10], got 0"),
        ({"count": 2.5}, "t.count: expected an integer in [1, 10], got 2.5"),
        ({"count": True}, "t.count: expected an integer in [1, 10], got True"),
        ({"rate_hz": -1}, "t.rate_hz: expected a number > 0, got -1"),
        ({"rate_hz": "5"}, "t.rate_hz: expected a number > 0, got '5'"),
        ({"rate_hz": float("nan")}, "t.rate_hz: expected a number > 0, got nan"),
        ({"flag": 1}, "t.flag: expected true or false, got 1"),
        ({"names": ["a", "a"]}, "t.names: expected no repeated values, got ['a', 'a']"),
        (
            {"names": []},
            "t.names: expected a non-empty list of non-empty strings, got an empty list",
        ),
        ({"box": {"lo_m": [0, 0]}}, "t.box.lo_m: expected 3 numbers, got 2"),
        (
            {"box": {"lo_m": [0, "x", 0]}},
            "t.box.lo_m: expected a list of 3 numbers, got [0, 'x', 0]",
        ),
        (
            {"box": {"lo_m": [0, 0, 0], "gains": [0.5, 2.0]}},
            "t.box.gains: expected every value in [0, 1], got [0.5, 2.0]",
        ),
        ({"box": 4}, "t.box: expected a table, got 4"),
        ({"free": {"p": [1.0]}}, "t.free.p: expected 2 numbers, got 1"),
    ],
)
def test_every_problem_names_the_key_and_what_was_expected(change: dict, message: str) -> None:  # type: ignore[type-arg]
    assert problem(GOOD | change) == message


def test_missing_keys_and_the_good_case() -> None:
    assert problem({"box": {"lo_m": [0, 0, 0]}}) == "t.name: missing required key"
    t = validate(Table, GOOD | {"rate_hz": 2}, source="f.toml", prefix="t")
    assert t.rate_hz == 2.0 and isinstance(t.rate_hz, float)  # an integer is a number
    with pytest.raises(FileError, match=r"f\.toml: t: expected a table, got 3"):
        validate(Table, 3, source="f.toml", prefix="t")


@section("demo")
class Demo:
    """A section: a frozen dataclass validated on construction and replace."""

    x: Annotated[float, Field(gt=0, description="a positive thing, s")] = 1.0
    items: Annotated[list[int], Field(description="some items")] = dataclasses.field(
        default_factory=lambda: [1]
    )


def test_sections_are_dataclasses_that_validate() -> None:
    d = Demo()
    assert dataclasses.replace(d, x=2).x == 2.0 and dataclasses.asdict(d) == {
        "x": 1.0,
        "items": [1],
    }
    with pytest.raises(SchemaError, match=r"^demo\.x: expected a number > 0, got 0$"):
        dataclasses.replace(d, x=0)
    with pytest.raises(SchemaError, match=r"demo\.y: unknown key; \[demo\] has: items, x"):
        Demo(y=1)  # type: ignore[call-arg]
    with pytest.raises(dataclasses.FrozenInstanceError):
        d.x = 3.0  # type: ignore[misc]


def test_one_toml_reader_and_writer(tmp_path: Path) -> None:
    text = dump_toml({"a": {"x": 1.5, "s": 'q"uote', "l": [1, 2]}}, {"a.x": "seconds"})
    assert "x = 1.5  # seconds" in text
    path = tmp_path / "t.toml"
    path.write_text(text)
    assert read_toml(path) == {"a": {"x": 1.5, "s": 'q"uote', "l": [1, 2]}}
    path.write_text("[a\n")
    with pytest.raises(FileError, match="invalid TOML"):
        read_toml(path)
    with pytest.raises(FileError, match="file not found"):
        read_toml(tmp_path / "nope.toml")
