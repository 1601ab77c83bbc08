"""Locate the data folders (robots/, config/, sim/) in a source tree or an installed wheel.

A wheel carries them under ``vote_ctrl/_data/``; an editable install or a plain checkout finds
them at the repository root, next to the ``vote_ctrl`` package.
"""

from __future__ import annotations

from pathlib import Path

from vote_ctrl.errors import ResourceError

_PACKAGE_DIR = Path(__file__).resolve().parent
DATA_KINDS = ("robots", "config", "sim")


def data_dir(kind: str) -> Path:
    """Return the folder holding data of ``kind`` (one of ``robots``, ``config``, ``sim``)."""
    if kind not in DATA_KINDS:
        raise ValueError(f"unknown data kind {kind!r}; expected one of {DATA_KINDS}")
    for candidate in (_PACKAGE_DIR / "_data" / kind, _PACKAGE_DIR.parent / kind):
        if candidate.is_dir():
            return candidate
    raise ResourceError(
        f"data folder '{kind}/' not found next to the package ({_PACKAGE_DIR}); reinstall vote-ctrl"
    )


def is_path(text: str) -> bool:
    """Whether a ``--robot`` / ``--task`` value is a path (``./myrobot``, ``~/arms/x``,
    ``tasks/mine.toml``, an absolute path) rather than the name of a shipped one."""
    return "/" in text or text.startswith((".", "~")) or text.endswith(".toml")


def robot_dir(name: str) -> Path:
    """Folder of robot ``name``: ``robots/<name>/`` holding robot.toml and its MJCF, or, for a
    path (:func:`is_path`, relative to the working directory), that folder, resolved."""
    if is_path(name):
        path = Path(name).expanduser().resolve()
        if path.is_file() and path.name == "robot.toml":
            path = path.parent
        if not (path / "robot.toml").is_file():
            raise ResourceError(f"robot folder {name!r} ({path}) has no robot.toml")
        return path
    root = data_dir("robots")
    path = root / name
    if not (path / "robot.toml").is_file():
        known = sorted(p.name for p in root.iterdir() if (p / "robot.toml").is_file())
        raise ResourceError(f"unknown robot {name!r}; known robots: {', '.join(known) or 'none'}")
    return path


def task_file(name: str) -> Path:
    """TOML file of task ``name`` (``sim/tasks/<name>.toml``), or, for a path (:func:`is_path`,
    relative to the working directory), that file, resolved."""
    if is_path(name):
        path = Path(name).expanduser().resolve()
        if not path.is_file():
            raise ResourceError(f"task file {name!r} ({path}) not found")
        return path
    root = data_dir("sim") / "tasks"
    path = root / f"{name}.toml"
    if not path.is_file():
        known = sorted(p.stem for p in root.glob("*.toml")) if root.is_dir() else []
        raise ResourceError(f"unknown task {name!r}; known tasks: {', '.join(known) or 'none'}")
    return path


def preset_file(name_or_path: str) -> Path:
    """A preset: a path to a TOML file, or the name of ``config/<name>.toml``."""
    as_path = Path(name_or_path)
    if as_path.suffix == ".toml" and as_path.is_file():
        return as_path
    path = data_dir("config") / f"{name_or_path}.toml"
    if not path.is_file():
        root = data_dir("config")
        known = sorted(p.stem for p in root.glob("*.toml") if p.stem != "default")
        raise ResourceError(
            f"unknown preset {name_or_path!r}; known presets: {', '.join(known) or 'none'}"
        )
    return path
