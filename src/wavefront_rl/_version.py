"""The package's one version string: ``pyproject.toml``'s, read from the installed metadata.

A module of its own so that any layer can record the version without importing the package's
``__init__`` (which would make an import cycle).
"""

from importlib.metadata import PackageNotFoundError as _NotFound
from importlib.metadata import version as _version

try:
    __version__ = _version("wavefront-rl")
except _NotFound:  # running from a source tree that was never installed
    __version__ = "0+unknown"
