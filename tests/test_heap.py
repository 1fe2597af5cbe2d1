"""Freed memory kept for the next training step (glibc ``mallopt``), checked in a fresh
process, whose allocator starts with glibc's defaults."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

PROBE = r"""
import ctypes, json, sys

class MallInfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in (
        "arena", "ordblks", "smblks", "hblks", "hblkhd",
        "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost")]

libc = ctypes.CDLL(None)
libc.malloc.restype = ctypes.c_void_p
libc.free.argtypes = [ctypes.c_void_p]
libc.mallinfo2.restype = MallInfo2

def probe():
    # A 1 MiB block: from mmap (hblks grows) or from the heap?
    before = libc.mallinfo2().hblks
    block = libc.malloc(1 << 20)
    mapped = libc.mallinfo2().hblks > before
    libc.free(block)
    # 8 MiB of 8 KiB blocks, all freed: how much stays free at the heap's top?
    blocks = [libc.malloc(8192) for _ in range(1024)]
    for b in reversed(blocks):
        libc.free(b)
    return {"mapped": mapped, "kept": libc.mallinfo2().keepcost}

default = probe()
from skyshield.heap import retain_freed_memory
applied = retain_freed_memory()
again = retain_freed_memory()
print(json.dumps({"default": default, "applied": applied, "again": again, "retained": probe()}))
"""


def _run_probe(env: dict[str, str]) -> dict:
    if not hasattr(os, "confstr") or not os.confstr("CS_GNU_LIBC_VERSION"):
        pytest.skip("glibc only")
    import ctypes

    if not hasattr(ctypes.CDLL(None), "mallinfo2"):
        pytest.skip("glibc older than 2.33 (no mallinfo2)")
    clean = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    out = subprocess.run(
        [sys.executable, "-c", PROBE], env={**clean, **env}, capture_output=True, text=True,
        check=True, timeout=120,
    )  # fmt: skip
    return json.loads(out.stdout)


def test_freed_memory_is_kept_for_reuse():
    result = _run_probe({})
    assert result["applied"] and result["again"]
    # glibc's defaults: a 1 MiB block is a fresh mapping, freed memory goes back at once
    assert result["default"]["mapped"]
    assert result["default"]["kept"] < 1 << 20
    # retained: the block comes from the heap, and the freed 8 MiB stay there
    assert not result["retained"]["mapped"]
    assert result["retained"]["kept"] >= 8 << 20


def test_a_users_own_setting_is_left_alone():
    result = _run_probe({"MALLOC_TOP_PAD_": "0"})
    assert result["applied"]
    assert result["retained"]["kept"] < 1 << 20  # the user's pad of 0, not ours
