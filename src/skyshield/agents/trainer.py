"""The training loop: a population of agents, each fed by ``num_envs`` envs of one batched sim.

``train(specs, config, run_dirs)`` trains every member of ``specs`` together (one batched
forward and update for all) and writes, per member directory::

    config.json              resolved config + algorithm, α, seed
    episodes.csv             one row per training episode (phase, reward, conflicts, …)
    evaluation.csv           deterministic evaluation episodes after training
    agent.json + agent-<hash>.safetensors  the trained agent (``TrainedAgent.load``)
    checkpoint/state.*       everything needed to resume (weights, optimiser states, replay
                             buffer, normaliser, random generators, counters)
    tb/                      TensorBoard events (``tensorboard = true``)

Training ``P`` members together or one after another gives the same members up to float
rounding: every random stream is the member's own (see ``population.STREAM_*``).

Each member is checkpointed on its own, when it completes an episode (every
``checkpoint_every`` episodes; by default every one), so a run killed at any moment loses at
most ``checkpoint_every`` completed episodes per member, plus the ones in flight. Resuming
(``resume=True``) restores every member's last checkpoint exactly, replay buffer included;
members of a population may resume from different moments, and a member that had not been
checkpointed yet starts afresh. Episodes in flight at the checkpoint are flown again from
their start (each env's generator is restored to the state it had when that episode began);
their transitions already in the buffer stay there. With one env per member every checkpoint
is at an episode boundary of that member, and a resumed run is the uninterrupted one bit for
bit, populations included (a member's update never depends on the other members' masks; see
:mod:`skyshield.agents.stacked`). Tested with SIGKILL: docs/reliability.md.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from skyshield.agents.algorithms import MemberSpec
from skyshield.agents.checkpoint import read_checkpoint, write_checkpoint
from skyshield.agents.policy import TrainedAgent, member_agent
from skyshield.agents.population import (
    STREAM_ENV,
    STREAM_EVAL,
    Population,
    member_seed_sequence,
    memory_estimate,
)
from skyshield.config import TrainConfig
from skyshield.envs.simulator import DeconflictionSim
from skyshield.errors import CheckpointError, ConfigError
from skyshield.heap import retain_freed_memory
from skyshield.io import atomic_write_csv, atomic_write_text
from skyshield.rollout import rollout

STATE_FORMAT = "skyshield-train-state"
EPISODE_COLUMNS = (
    "member",
    "episode",
    "phase",
    "reward",
    "steps",
    "conflicts",
    "cost",
    "multiplier",
    "reached_goal",
    "min_separation",
    "env_steps",
    "updates",
    "wall_s",
)
EVAL_COLUMNS = (
    "member",
    "seed",
    "reward",
    "steps",
    "conflicts",
    "conflict_free",
    "reached_goal",
    "min_separation",
    "path_length",
)


@dataclass
class TrainResult:
    """What training produced for one member."""

    spec: MemberSpec
    agent: TrainedAgent
    episodes: list[dict[str, Any]]
    evaluation: list[dict[str, Any]]
    directory: Path | None
    wall_s: float
    env_steps: int

    @property
    def training_rewards(self) -> np.ndarray:
        return np.array([row["reward"] for row in self.episodes])

    @property
    def exploration_rewards(self) -> np.ndarray:
        return np.array([r["reward"] for r in self.episodes if r["phase"] == "exploration"])

    @property
    def exploitation_rewards(self) -> np.ndarray:
        return np.array([r["reward"] for r in self.episodes if r["phase"] == "exploitation"])

    @property
    def eval_reward(self) -> float:
        return (
            float(np.mean([row["reward"] for row in self.evaluation]))
            if self.evaluation
            else math.nan
        )


class Callback:
    """Hooks called by :func:`train`; subclass and override what you need."""

    def on_episode_end(self, member: int, row: dict[str, Any]) -> None:
        """A counted training episode of member ``member`` ended."""

    def on_checkpoint(self, completed: np.ndarray, members: np.ndarray) -> None:
        """Resumable checkpoints of ``members`` (a boolean mask) have just been written;
        ``completed`` counts every member's completed episodes."""

    def on_training_end(self, results: list[TrainResult]) -> None:
        """Training and evaluation of every member are done."""


class _State:
    """Loop counters of a run (saved in checkpoints)."""

    def __init__(self, p: int, e: int) -> None:
        self.completed = np.zeros(p, dtype=np.int64)
        self.next_episode = np.full(p, e, dtype=np.int64)
        self.episode_index = np.tile(np.arange(e, dtype=np.int64), (p, 1))
        self.env_steps = np.zeros(p, dtype=np.int64)
        self.vector_steps = np.zeros(p, dtype=np.int64)  # env steps taken by each member
        self.wall_s = np.zeros(p)
        #: Safety cost (steps within ``cost_margin`` of a sphere) of each env's episode so
        #: far; an episode in flight at a checkpoint is flown again, so it is not saved.
        self.episode_cost = np.zeros((p, e))
        self.rows: list[list[dict[str, Any]]] = [[] for _ in range(p)]


def train(
    specs: Sequence[MemberSpec],
    config: TrainConfig,
    run_dirs: Sequence[str | Path] | None = None,
    *,
    resume: bool = False,
    progress: bool = False,
    callbacks: Sequence[Callback] = (),
) -> list[TrainResult]:
    """Train every member of ``specs`` together and return one :class:`TrainResult` each.

    Args:
        specs: the members (algorithm, α, seed, name).
        config: shared hyperparameters.
        run_dirs: one output directory per member, or None to write nothing (no checkpoints).
        resume: continue from the checkpoints in ``run_dirs``.
        progress: show a progress bar (reward and env-steps/s).
        callbacks: extra hooks (logging, early stop by raising, …).

    Sets the process's torch threads to ``config.torch_threads`` for the run (restored after)
    and, on glibc, has the C heap keep freed memory for reuse from then on
    (:func:`skyshield.heap.retain_freed_memory`).
    """
    specs = list(specs)
    dirs = [Path(d) for d in run_dirs] if run_dirs is not None else None
    if dirs is not None and len(dirs) != len(specs):
        raise ValueError("give one run directory per member")
    if len({(s.algorithm, s.alpha, s.seed) for s in specs}) != len(specs):
        raise ConfigError("two members have the same algorithm, alpha and seed")
    if resume and dirs is None:
        raise ConfigError("resume needs run directories")
    if dirs is not None and not resume:
        for d in dirs:
            if (d / "checkpoint" / "state.json").exists() or (d / "agent.json").exists():
                raise ConfigError(
                    f"'{d}' already holds a training run; resume it or choose "
                    "another output directory"
                )
    _check_memory(config, len(specs))
    threads = torch.get_num_threads()
    if config.torch_threads:
        torch.set_num_threads(config.torch_threads)
    retain_freed_memory()  # the updates' temporaries stay mapped from step to step
    try:
        return _Run(specs, config, dirs, resume, progress, list(callbacks)).run()
    finally:
        torch.set_num_threads(threads)


def _check_memory(config: TrainConfig, members: int) -> None:
    """A clear error, before allocating, for a run this machine's memory cannot hold."""
    import os

    try:
        total = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (AttributeError, OSError, ValueError):  # not POSIX: let the allocator decide
        return
    need = memory_estimate(config, members)
    if need > total:
        raise ConfigError(
            f"training {members} member(s) needs ≈ {need / 2**30:.3g} GiB (buffer_size = "
            f"{config.buffer_size}, hidden = {list(config.hidden)}), more than this machine's "
            f"{total / 2**30:.3g} GiB"
        )


class _Run:
    def __init__(self, specs, config, dirs, resume, progress, callbacks) -> None:
        self.specs, self.config, self.dirs = specs, config, dirs
        p, e = len(specs), config.num_envs
        self.p, self.e = p, e
        self.pop = Population(specs, config)
        self.sim = DeconflictionSim.from_options(config.scenario, p * e)
        self.env_rngs = [
            np.random.default_rng(member_seed_sequence(s.seed, STREAM_ENV, i))
            for s in specs
            for i in range(e)
        ]
        self.start_states = [r.bit_generator.state for r in self.env_rngs]
        self.state = _State(p, e)
        if resume:
            self._restore()
        self.sim.reset(np.ones(p * e, dtype=bool), self.env_rngs)
        self.callbacks = callbacks
        self.writers = self._tensorboard() if (config.tensorboard and dirs) else None
        if progress:
            self.callbacks = [
                *callbacks,
                _ProgressBar(p * config.episodes, int(self.state.completed.sum())),
            ]
        if dirs is not None:
            for d, spec in zip(dirs, specs, strict=True):
                d.mkdir(parents=True, exist_ok=True)
                atomic_write_text(
                    d / "config.json",
                    json.dumps({"spec": spec.to_dict(), "config": config.to_dict()}, indent=2)
                    + "\n",
                )

    # ------------------------------------------------------------------- loop
    def run(self) -> list[TrainResult]:
        config, st, pop, sim = self.config, self.state, self.pop, self.sim
        p, e = self.p, self.e
        started = time.perf_counter()
        wall0 = st.wall_s.copy()
        while True:
            active = st.completed < config.episodes
            if not active.any():
                break
            obs = sim.observe().reshape(p, e, -1)
            random_phase = st.episode_index < config.exploration_episodes
            actions = pop.act(obs, random_phase)
            pop.normalizer.update(obs, mask=active)
            rewards, terminated, truncated = sim.step(actions.reshape(p * e, -1))
            next_obs = sim.observe().reshape(p, e, -1)
            costs = sim.cost(config.cost_margin).reshape(p, e)
            st.episode_cost += costs
            pop.buffer.add(
                obs,
                actions,
                rewards.reshape(p, e),
                next_obs,
                terminated.reshape(p, e),
                mask=active,
                costs=costs if pop.constrained else None,
            )
            st.env_steps[active] += e
            st.vector_steps[active] += 1
            st.wall_s = np.where(active, wall0 + time.perf_counter() - started, st.wall_s)
            ended = (terminated | truncated).reshape(p, e)
            due = self._end_episodes(ended, active) if ended.any() else None
            learning = (
                active
                & (st.completed >= config.exploration_episodes)
                & (pop.buffer.size >= config.batch_size)
                & (st.vector_steps % config.update_every == 0)
            )
            if learning.any():
                pop.update(learning)
            if due is not None and due.any() and self.dirs is not None:
                self._checkpoint(due)
        results = self._finish()
        for cb in self.callbacks:
            cb.on_training_end(results)
        return results

    def _end_episodes(self, ended: np.ndarray, active: np.ndarray) -> np.ndarray:
        """Count the ended episodes; returns the members whose checkpoint is due."""
        config, st = self.config, self.state
        metrics = self.sim.metrics()
        due = np.zeros(self.p, dtype=bool)
        for m, i in zip(*np.nonzero(ended), strict=True):
            k = m * self.e + i
            index = int(st.episode_index[m, i])
            if active[m] and index < config.episodes and st.completed[m] < config.episodes:
                cost = float(st.episode_cost[m, i])
                multiplier = self.pop.multiplier
                if multiplier is not None and index >= config.exploration_episodes:
                    multiplier.observe(int(m), cost)  # the policy's episodes, not random ones
                row = {
                    "member": self.specs[m].name,
                    "episode": index,
                    "phase": "exploration"
                    if index < config.exploration_episodes
                    else "exploitation",
                    "reward": float(metrics["total_reward"][k]),
                    "steps": int(metrics["steps"][k]),
                    "conflicts": int(metrics["conflicts"][k]),
                    "cost": cost,
                    "multiplier": float(multiplier.value[m]) if multiplier is not None else 0.0,
                    "reached_goal": bool(metrics["reached_goal"][k]),
                    "min_separation": float(metrics["min_separation"][k]),
                    "env_steps": int(st.env_steps[m]),
                    "updates": int(self.pop.updates[m]),
                    "wall_s": round(float(st.wall_s[m]), 3),
                }
                st.rows[m].append(row)
                st.completed[m] += 1
                every = config.checkpoint_every
                if (every and st.completed[m] % every == 0) or st.completed[m] == config.episodes:
                    due[m] = True
                for cb in self.callbacks:
                    cb.on_episode_end(int(m), row)
                if self.writers is not None:
                    w = self.writers[m]
                    w.add_scalar("train/episode_reward", row["reward"], index)
                    w.add_scalar("train/conflicts", row["conflicts"], index)
                    w.add_scalar("train/critic_loss", self.pop.last_losses["critic"][m], index)
                    w.add_scalar("train/cost", row["cost"], index)
                    if multiplier is not None:
                        w.add_scalar("train/multiplier", row["multiplier"], index)
            st.episode_cost[m, i] = 0.0
            st.episode_index[m, i] = st.next_episode[m]
            st.next_episode[m] += 1
            self.start_states[k] = self.env_rngs[k].bit_generator.state
        self.sim.reset(ended.reshape(-1), self.env_rngs)
        return due

    def _finish(self) -> list[TrainResult]:
        results = []
        for m, spec in enumerate(self.specs):
            agent = self.export(m)
            seeds = evaluation_seeds(spec.seed, self.config.eval_episodes)
            evaluation = []
            if seeds:
                episodes, _ = rollout(agent, self.config.scenario, seeds)
                evaluation = [
                    {
                        "member": spec.name,
                        "seed": ep.seed,
                        "reward": ep.total_reward,
                        "steps": ep.steps,
                        "conflicts": ep.conflicts,
                        "conflict_free": ep.conflict_free,
                        "reached_goal": ep.reached_goal,
                        "min_separation": ep.min_separation,
                        "path_length": ep.path_length,
                    }
                    for ep in episodes
                ]
            agent.progress["eval_reward"] = (
                float(np.mean([r["reward"] for r in evaluation])) if evaluation else None
            )
            d = self.dirs[m] if self.dirs is not None else None
            if d is not None:
                atomic_write_csv(d / "episodes.csv", self.state.rows[m], EPISODE_COLUMNS)
                atomic_write_csv(d / "evaluation.csv", evaluation, EVAL_COLUMNS)
                agent.save(d)
            results.append(
                TrainResult(
                    spec,
                    agent,
                    list(self.state.rows[m]),
                    evaluation,
                    d,
                    float(self.state.wall_s[m]),
                    int(self.state.env_steps[m]),
                )
            )
        if self.writers is not None:
            for w in self.writers:
                w.close()
        return results

    def export(self, m: int) -> TrainedAgent:
        st = self.state
        progress = {
            "episodes": int(st.completed[m]),
            "env_steps": int(st.env_steps[m]),
            "updates": int(self.pop.updates[m]),
            "gradient_steps": int(self.pop.gradient_steps[m]),
            "wall_s": float(st.wall_s[m]),
        }
        return member_agent(self.pop, m, progress)

    def _tensorboard(self):
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            raise ConfigError(
                "tensorboard = true needs the tensorboard package: "
                "pip install 'skyshield[tensorboard]'"
            ) from None
        return [SummaryWriter(log_dir=str(d / "tb")) for d in self.dirs]

    # ----------------------------------------------------------- checkpoints
    def _checkpoint(self, members: np.ndarray) -> None:
        st = self.state
        for m in np.flatnonzero(members):
            tensors, member = self.pop.member_state(int(m))
            envs = range(m * self.e, (m + 1) * self.e)
            meta = {
                "spec": self.specs[m].to_dict(),
                "config": self.config.to_dict(),
                "counters": {
                    "completed": int(st.completed[m]),
                    "next_episode": int(st.next_episode[m]),
                    "episode_index": st.episode_index[m].tolist(),
                    "env_steps": int(st.env_steps[m]),
                    "vector_steps": int(st.vector_steps[m]),
                    "wall_s": float(st.wall_s[m]),
                    **member["counters"],
                },
                "normalizer": member["normalizer"],
                **({"multiplier": member["multiplier"]} if "multiplier" in member else {}),
                "rngs": {**member["rngs"], "envs": [self.start_states[k] for k in envs]},
                "episodes": st.rows[m],
            }
            write_checkpoint(self.dirs[m] / "checkpoint" / "state", STATE_FORMAT, tensors, meta)
        for cb in self.callbacks:
            cb.on_checkpoint(st.completed.copy(), members.copy())

    def _restore(self) -> None:
        stems = [d / "checkpoint" / "state" for d in self.dirs]
        found = [stem.with_suffix(".json").is_file() for stem in stems]
        if not any(found):
            raise CheckpointError(f"no checkpoint at '{stems[0].with_suffix('.json')}'")
        for m, d in enumerate(self.dirs):
            if found[m]:  # a member killed before its first checkpoint starts afresh
                self._restore_member(
                    m, *read_checkpoint(stems[m], STATE_FORMAT), f"checkpoint of '{d}'"
                )

    def _restore_member(self, m: int, meta: dict[str, Any], tensors, where: str) -> None:
        spec, st = self.specs[m], self.state
        if meta.get("spec") != spec.to_dict():
            raise CheckpointError(
                f"{where} was written for {meta.get('spec')}, not {spec.to_dict()}"
            )
        saved = {**ADDED_CONFIG_FIELDS, **meta.get("config", {})}
        if saved != self.config.to_dict():
            changed = sorted(k for k, v in self.config.to_dict().items() if saved.get(k) != v)
            raise CheckpointError(
                f"{where} used a different config (fields: {', '.join(changed)}); resume with "
                "the same settings"
            )
        self.pop.load_member_state(m, tensors, meta, where)
        try:
            c = meta["counters"]
            st.completed[m], st.next_episode[m] = c["completed"], c["next_episode"]
            st.episode_index[m] = np.asarray(c["episode_index"], dtype=np.int64)
            st.env_steps[m], st.wall_s[m] = c["env_steps"], c["wall_s"]
            st.vector_steps[m] = c["vector_steps"]
            for i, state in enumerate(meta["rngs"]["envs"]):
                k = m * self.e + i
                self.env_rngs[k].bit_generator.state = state
                self.start_states[k] = state
            st.rows[m] = list(meta["episodes"])
        except (KeyError, TypeError, ValueError, RuntimeError) as exc:
            raise CheckpointError(f"{where} is inconsistent ({exc})") from None


#: Config fields added after checkpoints were first written, with the value a checkpoint
#: written before (which lacks them) was trained with, so that it still resumes.
ADDED_CONFIG_FIELDS: dict[str, Any] = {
    "update_dtype": "float32",
    "constraint": "none",
    "cost_limit": 0.0,
    "cost_margin": 0.0,
    "lagrange_lr": 0.05,
    "lagrange_init": 0.0,
    "pid_gains": [0.1, 0.01, 0.01],
    "cost_hidden": [],
}


def evaluation_seeds(seed: int, episodes: int) -> list[int]:
    """Evaluation episode seeds of a member: a stream disjoint from the training envs'."""
    if episodes == 0:
        return []
    state = member_seed_sequence(seed, STREAM_EVAL).generate_state(episodes, np.uint32)
    return [int(s) for s in state]


class _ProgressBar(Callback):
    def __init__(self, total: int, done: int) -> None:
        from tqdm.auto import tqdm

        self.bar = tqdm(total=total, initial=done, unit="ep", dynamic_ncols=True)
        self.recent: list[float] = []
        self.start = time.perf_counter()
        self.steps = 0

    def on_episode_end(self, member: int, row: dict[str, Any]) -> None:
        self.recent = [*self.recent[-19:], row["reward"]]
        self.steps += row["steps"]
        rate = self.steps / max(time.perf_counter() - self.start, 1e-9)
        self.bar.set_postfix(
            reward=f"{np.mean(self.recent):.1f}", steps_s=f"{rate:.0f}", refresh=False
        )
        self.bar.update(1)

    def on_training_end(self, results: list[TrainResult]) -> None:
        self.bar.close()
