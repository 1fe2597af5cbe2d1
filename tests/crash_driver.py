"""A training process for the crash-safety tests (run as a script, killed with SIGKILL).

    python crash_driver.py JOB.json LOG [--resume] [--fault STEM:PHASE:N]

``JOB.json`` holds ``{"config": TrainConfig dict, "specs": [MemberSpec dicts], "dirs": [...]}``.
Every completed training episode appends ``member episode`` to ``LOG`` (unbuffered, so the
line survives a SIGKILL). ``--fault`` kills this process with SIGKILL inside the ``N``-th save
(1-based) of the checkpoint whose file stem is ``STEM`` (``state`` or ``agent``), at
``PHASE``:

    tensor-partial   half of the tensor file's bytes in a temporary file, nothing renamed
    tensor-written   the new tensor file is in place, the JSON still names the old one
    json-partial     half of the new JSON in a temporary file, nothing renamed
    json-written     the new JSON is in place, the superseded tensor file not yet removed
"""

from __future__ import annotations

import argparse
import json
import os
import signal
from pathlib import Path

from skyshield.agents import checkpoint
from skyshield.agents.algorithms import MemberSpec
from skyshield.agents.trainer import Callback, train
from skyshield.config import TrainConfig


def _die() -> None:
    os.kill(os.getpid(), signal.SIGKILL)


def _partial(path: Path, data: bytes) -> None:
    """What a writer killed half-way leaves: a temporary file named as the atomic writer
    names its own, holding half of the data."""
    path.parent.mkdir(parents=True, exist_ok=True)
    (path.parent / f".{path.name}.killed.tmp").write_bytes(data[: len(data) // 2])
    _die()


def install_fault(stem: str, phase: str, n: int) -> None:
    real_bytes, real_text = checkpoint.atomic_write_bytes, checkpoint.atomic_write_text
    saves = {"count": 0}

    def write_bytes(path, data):
        path = Path(path)
        if path.name.startswith(f"{stem}-"):
            saves["count"] += 1
            if saves["count"] == n and phase == "tensor-partial":
                _partial(path, data)
            real_bytes(path, data)
            if saves["count"] == n and phase == "tensor-written":
                _die()
            return path
        return real_bytes(path, data)

    def write_text(path, text):
        path = Path(path)
        if path.name == f"{stem}.json" and saves["count"] == n:
            if phase == "json-partial":
                _partial(path, text.encode())
            real_text(path, text)
            if phase == "json-written":
                _die()
            return path
        return real_text(path, text)

    checkpoint.atomic_write_bytes, checkpoint.atomic_write_text = write_bytes, write_text


class _Log(Callback):
    def __init__(self, path: str) -> None:
        self.handle = open(path, "a", buffering=1, encoding="utf-8")

    def on_episode_end(self, member, row):
        self.handle.write(f"{member} {row['episode']}\n")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("job")
    parser.add_argument("log")
    parser.add_argument("--resume", action="store_true")
    parser.add_argument("--fault")
    args = parser.parse_args()
    job = json.loads(Path(args.job).read_text())
    if args.fault:
        stem, phase, n = args.fault.split(":")
        install_fault(stem, phase, int(n))
    train(
        [MemberSpec(**s) for s in job["specs"]],
        TrainConfig.from_dict(job["config"]),
        job["dirs"],
        resume=args.resume,
        callbacks=[_Log(args.log)],
    )


if __name__ == "__main__":
    main()
