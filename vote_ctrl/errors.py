"""Exceptions a user can act on. The CLI prints them as one line and exits with code 2."""

from __future__ import annotations


class VoteCtrlError(Exception):
    """Base class of every error caused by user input (files, flags, payloads, frames)."""


class ConfigError(VoteCtrlError):
    """A configuration file or override is invalid.

    The message names the source (file path or ``--set`` flag), the dotted key and what was
    expected, e.g. ``config/default.toml: ensemble.tau: expected a number in [-1, 1], got 2.0``.
    """

    def __init__(self, source: str, key: str, problem: str) -> None:
        self.source = source
        self.key = key
        self.problem = problem
        where = f"{source}: {key}" if key else source
        super().__init__(f"{where}: {problem}")


class ResourceError(VoteCtrlError):
    """A named robot, preset or task does not exist in any data folder."""
