"""The C heap of a training process: keep the memory a step frees for the next step.

A population's update allocates and frees the same megabyte-sized temporaries every
iteration (activations, gradients, bfloat16 copies of the weights: one layer of 14 members
is 14 × 128 × 128 floats, 0.9 MB). glibc's ``malloc`` serves such blocks either from fresh
``mmap`` pages or from the top of its heap, which it hands back to the kernel as soon as more
than 128 KiB lies free there; either way the next step takes the memory back page by page,
each page a fault that the kernel zero-fills. :func:`retain_freed_memory` has glibc serve
every block under 32 MiB from its heap (``M_MMAP_THRESHOLD``) and keep up to 64 MiB free at
its top (``M_TOP_PAD``). It changes where memory comes from, never what is computed; the
figures are in ``benchmarks/RESULTS.md``.

glibc cannot go back to its adaptive default once either setting is made, so this is a
setting of the process, made once (the trainer makes it) and kept. Elsewhere than glibc
(macOS, musl, Windows) it does nothing: those allocators work differently.
"""

from __future__ import annotations

import ctypes
import os
import threading

#: ``mallopt`` parameter numbers (glibc's ``malloc.h``).
M_TOP_PAD, M_MMAP_THRESHOLD = -2, -3
#: Blocks below this come from the heap: glibc's largest mmap threshold on 64-bit systems.
HEAP_BLOCK_LIMIT = 32 * 1024 * 1024
#: Free memory kept at the heap's top: a few steps' temporaries of the largest populations.
RETAINED_BYTES = 64 * 1024 * 1024

_lock = threading.Lock()
_applied: bool | None = None


def _mallopt():
    """glibc's ``mallopt``, or None where the C library is not glibc."""
    try:
        if not os.confstr("CS_GNU_LIBC_VERSION"):
            return None
        return ctypes.CDLL(None).mallopt
    except (AttributeError, OSError, ValueError):
        return None


def retain_freed_memory() -> bool:
    """Make glibc keep freed memory for reuse (see the module); True if it is in effect.

    Idempotent; a setting the user made through ``MALLOC_MMAP_THRESHOLD_`` or
    ``MALLOC_TOP_PAD_`` is left as it is.
    """
    global _applied
    with _lock:
        if _applied is None:
            mallopt = _mallopt()
            settings = (
                ("MALLOC_MMAP_THRESHOLD_", M_MMAP_THRESHOLD, HEAP_BLOCK_LIMIT),
                ("MALLOC_TOP_PAD_", M_TOP_PAD, RETAINED_BYTES),
            )
            _applied = mallopt is not None and all(
                [mallopt(param, ctypes.c_int(value)) == 1  # every one made, none skipped
                 for name, param, value in settings if name not in os.environ]
            )  # fmt: skip
        return _applied
