"""Executors for independent jobs: in-process, a local process pool, or Ray.

``make_executor("local", workers)`` runs jobs in this process (``workers = 1``) or on a
process pool; ``make_executor("ray", workers)`` submits them as Ray tasks (``pip install
'skyshield[ray]'``), to the cluster at ``RAY_ADDRESS`` if set, else a local Ray instance.
The same job functions run either way, and each job is deterministic given its arguments, so
the results are the same. Ray tasks are retried if a worker dies (``max_retries``).

Executors run a list of jobs (``map``) or a graph of them (:func:`run_tasks`: each
:class:`Task` starts as soon as the tasks it comes ``after`` are done, at most ``workers`` at a
time, the most urgent first), so that a pipeline's stages overlap instead of waiting for the
slowest job of the stage before.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Hashable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, wait
from dataclasses import dataclass
from typing import Any

from skyshield.errors import ConfigError

Job = tuple[Callable[..., Any], tuple]
EXECUTORS = ("local", "ray")


def _call(fn: Callable[..., Any], args: tuple) -> Any:
    return fn(*args)


#: Seconds between a pool worker's checks that the process that made the pool still lives.
PARENT_POLL_S = 1.0


def _exit_with_parent(parent: int) -> None:
    """A pool worker's initializer: a daemon thread ends the worker once its parent is gone
    (a killed ``skyshield reproduce`` or ``encounters`` leaves no orphaned workers behind;
    the pool itself only stops its workers on a clean shutdown)."""
    import threading
    import time

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(PARENT_POLL_S)
        os._exit(1)

    threading.Thread(target=watch, name="skyshield-parent-watch", daemon=True).start()


class LocalExecutor:
    """Jobs in this process, or on ``workers`` processes (``concurrent.futures``), which
    end themselves when this process dies."""

    def __init__(self, workers: int = 1) -> None:
        self.workers = int(workers)
        self._pool = None
        if self.workers > 1:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor

            self._pool = ProcessPoolExecutor(
                self.workers,
                mp_context=multiprocessing.get_context("spawn"),
                initializer=_exit_with_parent,
                initargs=(os.getpid(),),
            )

    def map(self, jobs: Sequence[Job]) -> list[Any]:
        if self._pool is None:
            return [fn(*args) for fn, args in jobs]
        futures = [self._pool.submit(_call, fn, args) for fn, args in jobs]
        return [f.result() for f in futures]

    def submit(self, fn: Callable[..., Any], args: tuple) -> Future:
        """Start one job; in this process (``workers = 1``) it runs before this returns."""
        if self._pool is not None:
            return self._pool.submit(_call, fn, args)
        future: Future = Future()
        try:
            future.set_result(fn(*args))
        except BaseException as exc:  # re-raised by result(), as a pool's future would
            future.set_exception(exc)
        return future

    def wait_any(self, handles: Sequence[Future]) -> list[Future]:
        """The handles of jobs that have finished (at least one; blocks until then)."""
        return list(wait(handles, return_when=FIRST_COMPLETED).done)

    def result(self, handle: Future) -> Any:
        return handle.result()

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
        self.workers = max(int(workers), 1)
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

    def submit(self, fn: Callable[..., Any], args: tuple) -> Any:
        return self._remote.remote(fn, args)

    def wait_any(self, handles: Sequence[Any]) -> list[Any]:
        return list(self.ray.wait(list(handles), num_returns=1)[0])

    def result(self, handle: Any) -> Any:
        return self.ray.get(handle)

    def close(self) -> None:
        if self._started:
            self.ray.shutdown()


@dataclass(frozen=True)
class Task:
    """One job of a graph: ``fn(*args)``, started once every task in ``after`` is done.
    Ready tasks start in ascending ``priority`` (then in the order given)."""

    key: Hashable
    fn: Callable[..., Any]
    args: tuple
    after: tuple[Hashable, ...] = ()
    priority: Any = 0


def run_tasks(
    executor: LocalExecutor | RayExecutor,
    tasks: Sequence[Task],
    on_done: Callable[[Hashable, Any], None] | None = None,
    on_start: Callable[[Hashable], None] | None = None,
) -> dict[Hashable, Any]:
    """Run a graph of tasks, at most ``executor.workers`` at a time; each task's result by
    key. ``on_start(key)`` and ``on_done(key, result)`` are called in this process as each
    task starts and finishes (while the others run on). A dependency on a key that is not
    among ``tasks`` counts as met (a stage that was skipped). The first failing task's error
    is raised once the tasks already running have finished."""
    keys = [t.key for t in tasks]
    if len(set(keys)) != len(keys):
        raise ValueError("task keys must be unique")
    known = set(keys)
    order = {t.key: i for i, t in enumerate(tasks)}
    waiting = {t.key: t for t in tasks}
    results: dict[Hashable, Any] = {}
    running: dict[Any, Hashable] = {}
    failure: BaseException | None = None
    while (waiting and failure is None) or running:
        if failure is None:
            ready = sorted(
                (
                    t
                    for t in waiting.values()
                    if all(d in results or d not in known for d in t.after)
                ),
                key=lambda t: (t.priority, order[t.key]),
            )
            for task in ready[: max(executor.workers - len(running), 0)]:
                del waiting[task.key]
                if on_start is not None:
                    on_start(task.key)
                running[executor.submit(task.fn, task.args)] = task.key
            if not running:
                raise ValueError(f"tasks wait on each other: {sorted(map(str, waiting))}")
        for handle in executor.wait_any(list(running)):
            key = running.pop(handle)
            try:
                results[key] = executor.result(handle)
            except BaseException as exc:
                failure = failure or exc
                continue
            if on_done is not None and failure is None:
                on_done(key, results[key])
    if failure is not None:
        raise failure
    return results


def make_executor(name: str, workers: int = 1):
    if name not in EXECUTORS:
        raise ConfigError(f"unknown executor {name!r} (choose from {', '.join(EXECUTORS)})")
    if workers < 1:
        raise ConfigError(f"workers must be ≥ 1, got {workers}")
    return LocalExecutor(workers) if name == "local" else RayExecutor(workers)
