"""Exceptions a user can act on. The CLI prints them as one line and exits with code 2."""

from __future__ import annotations


class VoteCtrlError(Exception):
    """Base class of every error caused by user input (files, flags, payloads, frames)."""


class ResourceError(VoteCtrlError):
    """A named robot, preset or task does not exist in any data folder."""


class FileError(VoteCtrlError):
    """A file (or a flag, or a record) holds a bad value: the message names the source, the
    dotted key and the problem, ``source: key: problem``. Subclasses only say what kind of
    file it was."""

    def __init__(self, source: str, key: str, problem: str) -> None:
        self.source = source
        self.key = key
        self.problem = problem
        where = f"{source}: {key}" if key else source
        super().__init__(f"{where}: {problem}")


class ConfigError(FileError):
    """A configuration file or override is invalid, e.g. ``config.toml: ensemble.tau:
    expected a number in [-1, 1], got 2.0`` (the source may be a ``--set`` flag)."""
