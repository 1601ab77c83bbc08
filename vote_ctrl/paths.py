"""Output paths checked before anything runs: a run that would fail to write its result at
the end is refused at the start, with the flag and the problem named (``OutputError``).

Writability is probed by creating (and removing) a file: permission bits say nothing to root,
and some file systems refuse creation whatever the bits say (``/proc``, read-only mounts).
Missing parent directories are never created: a typo in a path is an error, not a new folder.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

from vote_ctrl.errors import VoteCtrlError


class OutputError(VoteCtrlError):
    """An output path that cannot be used (names the flag, the path and the problem)."""


def create_error(directory: Path) -> OSError | None:
    """None when a file can be created (and is removed again) in ``directory``, else the
    OSError that refused it: the one probe of every output check."""
    try:
        fd, name = tempfile.mkstemp(prefix=".vote-ctrl-probe-", dir=directory)
    except OSError as exc:
        return exc
    os.close(fd)
    with contextlib.suppress(OSError):
        os.unlink(name)
    return None


def probe_writable(directory: Path, flag: str, target: Path | None = None) -> None:
    """OutputError unless a file can be created in ``directory`` (an existing folder);
    ``target``: the path the flag named (for the message; default ``directory``)."""
    exc = create_error(directory)
    if exc is not None:
        where = "" if target is None or target == directory else f" in {directory}"
        raise OutputError(
            f"{flag} {target or directory}: cannot write{where} ({exc.strerror or exc})"
        )


def check_output_dir(
    path: str | Path, flag: str, *, may_exist: bool = False, hint: str = ""
) -> Path:
    """``path`` as a folder to write: not an existing file, its parent an existing writable
    folder; an existing non-empty folder only when ``may_exist`` (else OutputError, with
    ``hint``, e.g. "add --overwrite"). Nothing is created."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise OutputError(f"{flag} {p}: exists and is not a directory")
    if p.is_dir():
        if not may_exist and any(p.iterdir()):
            raise OutputError(
                f"{flag} {p}: exists and is not empty" + (f"; {hint}" if hint else "")
            )
        probe_writable(p, flag)
        return p
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        what = "is not a directory" if parent.exists() else "does not exist"
        raise OutputError(f"{flag} {p}: its parent {parent} {what} (create it first)")
    probe_writable(parent, flag, p)
    return p


def check_output_file(path: str | Path, flag: str, suffixes: tuple[str, ...] = ()) -> Path:
    """``path`` as a file to write: the suffix one of ``suffixes`` (when given), not a
    directory, its parent an existing writable folder. An existing file is replaced."""
    p = Path(path)
    if suffixes and p.suffix.lower() not in suffixes:
        raise OutputError(f"{flag} {p}: expected a {' or '.join(suffixes)} file")
    if p.is_dir():
        raise OutputError(f"{flag} {p}: is a directory")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        what = "is not a directory" if parent.exists() else "does not exist"
        raise OutputError(f"{flag} {p}: its parent {parent} {what} (create it first)")
    probe_writable(parent, flag, p)
    return p
