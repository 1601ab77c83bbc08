"""The shared strict TOML table reader: the caller's exception, dotted keys, typed getters."""

from __future__ import annotations

from typing import Any

import pytest

from vote_ctrl.strict_toml import StrictTable, describe, is_number


class Bad(Exception):
    def __init__(self, source: str, key: str, problem: str) -> None:
        self.source, self.key, self.problem = source, key, problem
        super().__init__(f"{source}: {key}: {problem}")


def table(data: dict[str, Any]) -> StrictTable:
    return StrictTable(data, "f.toml", "root", Bad)


def problem(call: Any) -> tuple[str, str]:
    with pytest.raises(Bad) as info:
        call()
    assert info.value.source == "f.toml"
    return info.value.key, info.value.problem


def test_sub_tables_use_the_callers_exception_and_dotted_keys() -> None:
    root = table({"a": {"b": {"c": "x"}}})
    inner = root.table("a").table("b")
    assert inner.key("c") == "root.a.b.c"
    assert problem(lambda: inner.number("c")) == (
        "root.a.b.c",
        "expected a finite number, got str 'x'",
    )
    assert problem(lambda: inner.string("d")) == ("root.a.b.d", "missing required key")


def test_finish_names_the_first_unread_key_and_the_keys_read() -> None:
    t = table({"z": 1, "y": 2, "x": 3, "w": 4})
    t.number("x")
    assert t.has("w") and not t.has("v")  # has() does not mark a key read
    assert problem(t.finish) == ("root.w", "unknown key (known keys: x)")
    t.items()
    t.finish()


def test_strings_and_blanks() -> None:
    t = table({"s": " ", "e": "", "l": ["a", "a"], "n": ["a", "a"], "m": ["a", " "]})
    assert problem(lambda: t.string("s"))[1] == "expected a non-empty string, got str ' '"
    assert t.string("s", blank_ok=True) == " "
    assert problem(lambda: t.string("e", blank_ok=True))[1].startswith("expected a non-empty")
    assert t.optional_string("absent") is None
    assert t.strings("l") == ("a", "a")
    assert problem(lambda: t.names("n"))[1] == "names must be unique, got ['a', 'a']"
    assert problem(lambda: t.names("m", 3))[1] == "expected 3 names, got 2"
    assert problem(lambda: t.strings("m"))[0] == "root.m"


def test_numbers_integers_and_intervals() -> None:
    t = table({"v": [1, 2, 0], "w": [0.5, 1.5], "i": 3, "b": True, "f": 3.0, "r": [2, 1]})
    assert problem(lambda: t.numbers("v", 3, positive=True))[1] == (
        "expected every value > 0, got [1, 2, 0]"
    )
    assert problem(lambda: t.numbers("w", 2, lo=0.0, hi=1.0))[1] == (
        "expected every value in [0.0, 1.0], got [0.5, 1.5]"
    )
    assert problem(lambda: t.numbers("w", 3))[1] == "expected 3 numbers, got 2"
    assert t.numbers("v", 3) == (1.0, 2.0, 0.0)
    assert t.integer("i", lo=1, hi=3) == 3
    assert problem(lambda: t.integer("i", lo=4, hi=5))[1] == "expected an integer in [4, 5], got 3"
    assert problem(lambda: t.integer("b", lo=0, hi=1))[1] == "expected an integer, got bool True"
    assert problem(lambda: t.integer("f", lo=0, hi=9))[1] == "expected an integer, got float 3.0"
    assert problem(lambda: t.number("b"))[1] == "expected a finite number, got bool True"
    assert problem(lambda: t.number("i", positive=True, hi=2.0))[1] == (
        "expected a number in [None, 2.0], got 3.0"
    )
    assert problem(lambda: t.interval("r"))[1] == (
        "expected [lo, hi] with lo <= hi, got [2.0, 1.0]"
    )
    assert t.interval("w") == (0.5, 1.5)


def test_helpers() -> None:
    assert is_number(1) and is_number(1.5) and not is_number(True) and not is_number("1")
    assert describe("x" * 100) == "str '" + "x" * 56 + "..."
