"""Ensemble training throughput: 5 AR-DDPG members trained together vs one after another.

Paper networks (3 × 128), batch 128, one update per env step, one env per member; α = 0.1 …
0.5. Env-steps/s (all members' steps) over the learning phase, with torch free to use every
core in both cases. Same members, same seeds, same code: "together" is one population of
five, "sequential" five populations of one.

The 27-member case is every agent of the 3-seed paper run (per seed: DDPG, the five AR-DDPG
members, PR-MDP, NR-MDP, AdvDDPG) as one population, against one AR-DDPG member (α = 0.3)
alone: ``per_member_ratio_27`` is the env-steps/s of all 27 members together over the one
member's, i.e. how many members train in the time one takes alone (27 if batching were free,
1 if it saved nothing; target ≥ 4). ``per_member_ratio_27_per_core`` is the same 27 agents
as one population per core (every other agent in each, one torch thread each, the processes
side by side), over the same one member alone.

``--update-dtype bfloat16`` trains the populations (together, the 27, the 27 per core) with
bfloat16 updates; the single-member baselines (sequential, alone) stay float32, their faster
setting (bfloat16 slows a single agent), so that every ratio compares each side at its best.

The one member alone runs on one torch thread, its faster setting (whole processes, five
pairs: 6.94 s against 7.06 s on two threads) and a steadier one. One member's learning
phase is short (a few seconds) and this machine's speed drifts, so it learns for three times
the populations' episodes and is measured twice, first and last; the ratios divide by the
mean of the two (``alone_first_last`` prints both).

Prints one JSON line: update_dtype, together_steps_per_s, sequential_steps_per_s, ratio
(target ≥ 2.5), steps_per_s_27, steps_per_s_27_per_core, alone_steps_per_s,
alone_first_last, per_member_ratio_27, per_member_ratio_27_per_core (target ≥ 4 for either).
"""

from __future__ import annotations

import argparse
import json
import os
import time

from skyshield.agents.algorithms import make_spec
from skyshield.agents.trainer import Callback, train
from skyshield.config import PRESETS, UPDATE_DTYPES
from skyshield.parallel import make_executor

ALPHAS = (0.1, 0.2, 0.3, 0.4, 0.5)


class _Clock(Callback):
    def __init__(self, exploration: int) -> None:
        self.exploration = exploration
        self.rows: dict[int, list[dict]] = {}
        self.times: dict[int, list[float]] = {}  # time.time() at each episode's end

    def on_episode_end(self, member, row) -> None:
        self.rows.setdefault(member, []).append(row)
        self.times.setdefault(member, []).append(time.time())

    def learning(self) -> tuple[int, float]:
        """Env steps and member-seconds of the learning phase, summed over members."""
        steps = sum(
            r[-1]["env_steps"] - r[self.exploration - 1]["env_steps"] for r in self.rows.values()
        )
        wall = max(r[-1]["wall_s"] for r in self.rows.values()) - min(
            r[self.exploration - 1]["wall_s"] for r in self.rows.values()
        )
        return steps, wall

    def clock_window(self) -> tuple[float, float]:
        """The learning phase's start and end as ``time.time()`` (comparable across
        processes)."""
        start = min(t[self.exploration - 1] for t in self.times.values())
        return start, max(t[-1] for t in self.times.values())


def paper_run_specs() -> list:
    """The 27 agents of the 3-seed paper run."""
    return [
        spec
        for seed in range(3)
        for spec in (
            make_spec("ddpg", seed),
            *(make_spec("ar-ddpg", seed, alpha) for alpha in ALPHAS),
            *(make_spec(name, seed) for name in ("pr-mdp", "nr-mdp", "adv-ddpg")),
        )
    ]


def steps_per_s(together: bool, config, specs=None) -> float:
    specs = specs or [make_spec("ar-ddpg", 0, alpha) for alpha in ALPHAS]
    groups = [specs] if together else [[s] for s in specs]
    steps, wall = 0, 0.0
    for group in groups:
        clock = _Clock(config.exploration_episodes)
        train(group, config, callbacks=[clock])
        s, w = clock.learning()
        steps, wall = steps + s, wall + w
    return steps / wall


def _learning_window(specs, config) -> tuple[int, float, float]:
    """One population's learning steps and the clock times (``time.time``) its learning phase
    started and ended: a job of its own process."""
    clock = _Clock(config.exploration_episodes)
    train(specs, config, callbacks=[clock])
    return (clock.learning()[0], *clock.clock_window())


def steps_per_s_per_core(config, specs) -> float:
    """All ``specs`` as one population per core, side by side: all their learning steps over
    the span from the first learning phase's start to the last one's end."""
    cores = os.cpu_count() or 1
    executor = make_executor("local", cores)
    try:
        one_thread = config.replace(torch_threads=1)
        windows = executor.map(
            [(_learning_window, (specs[i::cores], one_thread)) for i in range(cores)]
        )
    finally:
        executor.close()
    steps = sum(w[0] for w in windows)
    return steps / (max(w[2] for w in windows) - min(w[1] for w in windows))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=3, help="learning episodes per member")
    parser.add_argument(
        "--update-dtype",
        default="float32",
        choices=UPDATE_DTYPES,
        help="TrainConfig.update_dtype of the populations (the single members stay float32)",
    )
    args = parser.parse_args()
    config = PRESETS["paper"].replace(
        exploration_episodes=2,
        episodes=2 + args.episodes,
        eval_episodes=0,
        checkpoint_every=0,
    )
    populations = config.replace(update_dtype=args.update_dtype)
    one = [make_spec("ar-ddpg", 0, 0.3)]
    # The member alone: one thread (faster and steadier), three times the learning episodes.
    one_thread = config.replace(torch_threads=1, episodes=2 + 3 * args.episodes)
    alone_first = steps_per_s(True, one_thread, one)
    together = steps_per_s(True, populations)
    sequential = steps_per_s(False, config)
    all_27 = steps_per_s(True, populations, paper_run_specs())
    per_core_27 = steps_per_s_per_core(populations, paper_run_specs())
    alone_last = steps_per_s(True, one_thread, one)
    alone = (alone_first + alone_last) / 2
    print(
        json.dumps(
            {
                "update_dtype": args.update_dtype,
                "together_steps_per_s": round(together, 1),
                "sequential_steps_per_s": round(sequential, 1),
                "ratio": round(together / sequential, 3),
                "steps_per_s_27": round(all_27, 1),
                "steps_per_s_27_per_core": round(per_core_27, 1),
                "alone_steps_per_s": round(alone, 1),
                "alone_first_last": [round(alone_first, 1), round(alone_last, 1)],
                "per_member_ratio_27": round(all_27 / alone, 3),
                "per_member_ratio_27_per_core": round(per_core_27 / alone, 3),
            }
        )
    )


if __name__ == "__main__":
    main()
