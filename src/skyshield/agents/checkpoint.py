"""Pickle-free checkpoints: tensors in safetensors, metadata in JSON, both written atomically.

A checkpoint is a pair ``NAME.json`` + ``NAME-<hash>.safetensors``. The JSON names the format
and its version, the library version, the tensor file and its SHA-256, so a truncated,
bit-flipped or swapped tensor file is caught before any weight is used. Tensors are only
ever read with :func:`safetensors.torch.load` (no code can run while loading).

Overwriting a checkpoint is crash-safe: the new tensor file gets a new name (its hash), and
the JSON, written last with an atomic rename, switches from the old pair to the new one in
one step. A process killed at any moment of a save leaves the old pair or the new one
readable, never a mix; the superseded tensor file is removed once the JSON is committed.
(Version-1 checkpoints written before tensor files were named by hash, ``NAME.safetensors``
without a ``tensors_file`` entry, are still read.)
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load as load_safetensors
from safetensors.torch import save as save_safetensors

from skyshield._version import __version__
from skyshield.errors import CheckpointError
from skyshield.io import atomic_write_bytes, atomic_write_text

FORMAT_VERSION = 1
_HASH_CHARS = 16


def write_checkpoint(
    path_stem: str | Path,
    kind: str,
    tensors: Mapping[str, torch.Tensor],
    metadata: Mapping[str, Any],
) -> Path:
    """Write ``STEM-<hash>.safetensors`` then ``STEM.json`` (the JSON last: it commits the
    pair), then remove the tensor file the JSON named before. Returns the JSON path.
    """
    stem = Path(path_stem)
    blob = save_safetensors({k: v.detach().contiguous().cpu() for k, v in tensors.items()})
    digest = hashlib.sha256(blob).hexdigest()
    tensor_file = f"{stem.name}-{digest[:_HASH_CHARS]}.safetensors"
    header = {
        **document_header(kind),
        "tensors_file": tensor_file,
        "tensors_sha256": digest,
        **metadata,
    }
    text = json.dumps(header, indent=2, sort_keys=False, allow_nan=False, default=_json_default)
    atomic_write_bytes(stem.parent / tensor_file, blob)
    path = atomic_write_text(stem.with_suffix(".json"), text + "\n")
    _remove_superseded(stem, tensor_file)
    return path


def _remove_superseded(stem: Path, current: str) -> None:
    """Delete ``stem``'s older tensor files and temporary files left by interrupted saves."""
    name = re.escape(stem.name)
    stale = re.compile(
        rf"({name}-[0-9a-f]{{{_HASH_CHARS}}}\.safetensors|{name}\.safetensors"
        rf"|\.{name}(\.json|-[0-9a-f]{{{_HASH_CHARS}}}\.safetensors)\..+\.tmp)"
    )
    for path in stem.parent.iterdir():
        if path.name != current and stale.fullmatch(path.name):
            with contextlib.suppress(FileNotFoundError):
                path.unlink()


def read_checkpoint(
    path_stem: str | Path, kind: str
) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """Read and verify a pair written by :func:`write_checkpoint`.

    Raises:
        CheckpointError: missing files, unparsable JSON, wrong format or version, a tensor
            file whose hash does not match, or tensors that are not finite.
    """
    meta, tensor_path = _committed(Path(path_stem), kind)
    if not tensor_path.is_file():
        raise CheckpointError(f"'{tensor_path}' is missing")
    blob = tensor_path.read_bytes()
    if hashlib.sha256(blob).hexdigest() != meta.get("tensors_sha256"):
        raise CheckpointError(
            f"'{tensor_path}' does not match its metadata (truncated, "
            "corrupted or from another checkpoint)"
        )
    try:
        tensors = load_safetensors(blob)
    except (SafetensorError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"'{tensor_path}' cannot be read: {exc}") from None
    for name, tensor in tensors.items():
        if tensor.is_floating_point() and not torch.isfinite(tensor).all():
            raise CheckpointError(f"'{tensor_path}': tensor {name!r} is not finite")
    return meta, tensors


def _committed(stem: Path, kind: str) -> tuple[dict[str, Any], Path]:
    meta_path = stem.with_suffix(".json")
    if not meta_path.is_file():
        raise CheckpointError(f"no checkpoint at '{meta_path}'")
    meta = read_document(meta_path, kind)
    name = meta.get("tensors_file", f"{stem.name}.safetensors")
    if not isinstance(name, str) or not re.fullmatch(
        rf"{re.escape(stem.name)}(-[0-9a-f]{{{_HASH_CHARS}}})?\.safetensors", name
    ):
        raise CheckpointError(f"'{meta_path}' names an invalid tensor file: {name!r}")
    return meta, stem.parent / name


def document_header(kind: str) -> dict[str, Any]:
    """The keys every SkyShield JSON document starts with: its format, the format version and
    the library version that wrote it (:func:`read_document` checks the first two)."""
    return {"format": kind, "format_version": FORMAT_VERSION, "library_version": __version__}


def read_document(path: Path, kind: str) -> dict[str, Any]:
    """A JSON document of ``format == kind`` at the current format version.

    Raises:
        CheckpointError: unparsable JSON, another format, or another format version.
    """
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"'{path}' is not valid JSON ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != kind:
        found = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        raise CheckpointError(f"'{path}' is not a {kind} file (format: {found!r})")
    if doc.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"'{path}' has format version {doc.get('format_version')!r}; this SkyShield "
            f"reads version {FORMAT_VERSION} (written by skyshield "
            f"{doc.get('library_version', '?')})"
        )
    return doc


def expect_shape(
    tensors: Mapping[str, torch.Tensor], name: str, shape: tuple[int, ...], where: str
) -> torch.Tensor:
    """``tensors[name]``, checked to exist with ``shape`` (CheckpointError otherwise)."""
    if name not in tensors:
        raise CheckpointError(f"{where}: tensor {name!r} is missing")
    tensor = tensors[name]
    if tuple(tensor.shape) != tuple(shape):
        raise CheckpointError(
            f"{where}: tensor {name!r} has shape {tuple(tensor.shape)}, expected {tuple(shape)}"
        )
    return tensor


def _json_default(value: Any) -> Any:
    if hasattr(value, "tolist"):
        return value.tolist()
    if isinstance(value, tuple):
        return list(value)
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError("non-finite value in checkpoint metadata")
    raise TypeError(f"cannot store {type(value).__name__} in checkpoint metadata")
