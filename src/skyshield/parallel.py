"""Executors for independent jobs: in-process, a local process pool, or Ray.

``make_executor("local", workers)`` runs jobs in this process (``workers = 1``) or on a
process pool; ``make_executor("ray", workers)`` submits them as Ray tasks (``pip install
'skyshield[ray]'``), to the cluster at ``RAY_ADDRESS`` if set, else a local Ray instance.
The same job functions run either way, and each job is deterministic given its arguments, so
the results are the same. Ray tasks are retried if a worker dies (``max_retries``).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from typing import Any

from skyshield.errors import ConfigError

Job = tuple[Callable[..., Any], tuple]
EXECUTORS = ("local", "ray")


def _call(fn: Callable[..., Any], args: tuple) -> Any:
    return fn(*args)


class LocalExecutor:
    """Jobs in this process, or on ``workers`` processes (``concurrent.futures``)."""

    def __init__(self, workers: int = 1) -> None:
        self.workers = int(workers)
        self._pool = None
        if self.workers > 1:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor

            self._pool = ProcessPoolExecutor(
                self.workers, mp_context=multiprocessing.get_context("spawn")
            )

    def map(self, jobs: Sequence[Job]) -> list[Any]:
        if self._pool is None:
            return [fn(*args) for fn, args in jobs]
        futures = [self._pool.submit(_call, fn, args) for fn, args in jobs]
        return [f.result() for f in futures]

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()


class RayExecutor:
    """Jobs as Ray tasks, retried up to ``max_retries`` times if their worker dies."""

    def __init__(self, workers: int = 1, max_retries: int = 3) -> None:
        try:
            import ray
        except ImportError:
            raise ConfigError("--executor ray needs Ray: pip install 'skyshield[ray]'") from None
        self.ray = ray
        self._started = not ray.is_initialized()
        if self._started:
            address = os.environ.get("RAY_ADDRESS")
            ray.init(
                address=address,
                num_cpus=None if address else max(int(workers), 1),
                include_dashboard=False,
                log_to_driver=False,
                ignore_reinit_error=True,
            )
        self._remote = ray.remote(max_retries=max_retries)(_call)

    def map(self, jobs: Sequence[Job]) -> list[Any]:
        return self.ray.get([self._remote.remote(fn, args) for fn, args in jobs])

    def close(self) -> None:
        if self._started:
            self.ray.shutdown()


def make_executor(name: str, workers: int = 1):
    if name not in EXECUTORS:
        raise ConfigError(f"unknown executor {name!r} (choose from {', '.join(EXECUTORS)})")
    if workers < 1:
        raise ConfigError(f"workers must be ≥ 1, got {workers}")
    return LocalExecutor(workers) if name == "local" else RayExecutor(workers)
