"""The installed package's version (a leaf module: every layer may import it)."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("skyshield")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.0.0"
