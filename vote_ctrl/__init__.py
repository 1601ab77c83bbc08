"""vote-ctrl: a real-time execution stack for action-chunking VLA policies."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("vote-ctrl")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
