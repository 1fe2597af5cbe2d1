"""File helpers: atomic writes (a reader never sees a partially written file) and config reads.

Each writer writes to a temporary file in the target's directory, flushes and fsyncs it, then
renames it over the target with :func:`os.replace` (atomic on POSIX and Windows).
"""

from __future__ import annotations

import contextlib
import csv
import io
import os
import tempfile
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from skyshield.errors import ConfigError


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write UTF-8 ``text`` to ``path`` atomically."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_csv(
    path: str | Path, rows: Iterable[Mapping[str, object]], fieldnames: Sequence[str]
) -> Path:
    """Write ``rows`` (dicts keyed by ``fieldnames``) as a CSV file, atomically."""
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(fieldnames), lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return atomic_write_text(path, buffer.getvalue())


def read_csv_rows(path: str | Path) -> list[dict[str, str]]:
    """The rows of the CSV file ``path`` or, if only that exists, of ``path.gz``.

    Raises:
        ConfigError: naming the file, if neither exists.
    """
    import gzip

    path = Path(path)
    packed = path.with_name(path.name + ".gz")
    if not path.is_file() and packed.is_file():
        with gzip.open(packed, "rt", encoding="utf-8", newline="") as f:
            return list(csv.DictReader(f))
    if not path.is_file():
        raise ConfigError(f"'{path}' does not exist (nor '{packed.name}')")
    with open(path, encoding="utf-8", newline="") as f:
        return list(csv.DictReader(f))


def read_mapping_file(path: str | Path, what: str = "config file") -> dict[str, Any]:
    """Parse a ``.toml``, ``.yaml`` or ``.yml`` file whose top level is a table.

    Raises:
        ConfigError: naming the file, if it is missing, unreadable or not a table.
    """
    import tomllib

    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{what} '{path}' does not exist")
    suffix = path.suffix.lower()
    if suffix not in {".toml", ".yaml", ".yml"}:
        raise ConfigError(f"{what} '{path}': expected a .toml, .yaml or .yml file")
    try:
        text = path.read_text(encoding="utf-8")
        if suffix == ".toml":
            data = tomllib.loads(text)
        else:
            import yaml

            data = yaml.safe_load(text)
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{what} '{path}': cannot be parsed: {exc}") from None
    except Exception as exc:  # yaml.YAMLError and friends
        message = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ConfigError(f"{what} '{path}': cannot be parsed: {message}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{what} '{path}': the top level must be a table of keys")
    return data
