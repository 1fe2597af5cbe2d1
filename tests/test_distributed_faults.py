"""Distributed faults: Ray workers killed (SIGKILL) in the middle of a reproduction sweep.

Ray retries the lost task (``RayExecutor(max_retries=3)``): a retried training job resumes
from the trainer's checkpoints, a retried evaluation job is recomputed. The sweep completes
with the same results, byte for byte, as an undisturbed in-process run (which also shows that
the Ray executor and the local one agree).
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from skyshield.evaluation.reproduce import reproduce

pytestmark = pytest.mark.skipif(
    not sys.platform.startswith("linux"), reason="finds Ray workers through /proc"
)

# One env per member, so that a resumed training job is the uninterrupted one bit for bit.
OVERRIDES = ["num_envs=1"]
COMPARED = ("results/summary.csv", "results/episodes.csv", "seed0/calibration/calibration.json")


def _busy_ray_workers() -> list[int]:
    """PIDs of Ray workers running a task (title ``ray::_call``) started by this process."""
    parents, busy = {}, []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            text = stat.read_text()
            pid = int(stat.parent.name)
            parents[pid] = int(text.rsplit(")", 1)[1].split()[1])
            if (stat.parent / "cmdline").read_bytes().startswith(b"ray::_call"):
                busy.append(pid)
        except (OSError, ValueError, IndexError):
            continue
    me = os.getpid()

    def descends(pid: int) -> bool:
        for _ in range(16):
            pid = parents.get(pid, 0)
            if pid == me:
                return True
            if pid <= 1:
                return False
        return False

    return [pid for pid in busy if descends(pid)]


class _Killer(threading.Thread):
    """Kills one busy worker at a random moment of each stage named in ``stages``; in the
    train stage only once a training job has written a checkpoint (so that the retried job
    has something to resume from)."""

    def __init__(self, out: Path, stages: tuple[str, ...], seed: int) -> None:
        super().__init__(daemon=True)
        self.out, self.stages, self.rng = out, stages, np.random.default_rng(seed)
        self.started: list[str] = []  # stages whose first job has started, in order
        self.killed: list[tuple[str, int]] = []
        self.done = threading.Event()

    def log(self, line: str) -> None:
        self.started.append(line.split()[1].rstrip(":"))

    def run(self) -> None:
        while not self.done.is_set():
            # The next stage to hit, once it has started (the stages overlap: a later one may
            # have started too by the time this thread looks).
            pending = [s for s in self.stages if s not in {k for k, _ in self.killed}]
            stage = pending[0] if pending else None
            if stage in self.started and (
                stage != "train" or any(self.out.glob("seed0/*/*/checkpoint/state.json"))
            ):
                workers = _busy_ray_workers()
                if workers:
                    time.sleep(self.rng.uniform(0.2, 1.5))  # into the job
                    # (The stages overlap: the busy worker may by now run a later stage's
                    # job, which is retried all the same.)
                    workers = _busy_ray_workers()
                    if workers:
                        os.kill(int(self.rng.choice(workers)), signal.SIGKILL)
                        self.killed.append((stage, len(workers)))
            time.sleep(0.05)


def test_a_worker_killed_mid_sweep_is_retried_and_the_results_are_unchanged(tmp_path):
    pytest.importorskip("ray")
    undisturbed = tmp_path / "local"
    reproduce("smoke", undisturbed, train_overrides=OVERRIDES, log=lambda _: None)
    killer = _Killer(tmp_path / "ray", ("train", "evaluate"), seed=0)
    killer.start()
    try:
        reproduce(
            "smoke",
            tmp_path / "ray",
            executor="ray",
            workers=2,
            train_overrides=OVERRIDES,
            log=killer.log,
        )
    finally:
        killer.done.set()
        killer.join()
    assert [stage for stage, _ in killer.killed] == ["train", "evaluate"], killer.killed
    for name in COMPARED:
        assert (tmp_path / "ray" / name).read_bytes() == (undisturbed / name).read_bytes(), name
    print(f"Ray workers killed and retried: {killer.killed}")
