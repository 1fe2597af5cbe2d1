"""Training cost of the constrained learners (``paper-safe``) against the paper's (``paper``).

One seed's ensemble population (the DDPG reference and five AR-DDPG members, α 0.1 … 0.5)
and its baselines population (PR-MDP, NR-MDP, AdvDDPG), at paper sizes (3 × 128 networks,
batch 128, one update per env step, one env per member), each trained for ``--episodes``
episodes (one of them exploration) with the ``paper`` settings, the ``paper-safe`` ones,
and ``paper-safe`` with a smaller cost critic (``cost_hidden = (64, 64)``), in turn,
``--repeats`` times, in this one process. A constrained gradient step adds the
cost critic's gradient and Adam step and the players' gradients of ``J_c``; acting and the
env are the same. The learned policies fly episodes of other lengths, so the measure is the
training loop's wall time per loop step (every member steps its env and updates once per
loop step; the loop runs as many steps as its longest member), start-up included; the
first pair also compiles, so the ratio uses the medians of the later ones.

Prints one JSON line: per population the median milliseconds per loop step of each setting
and their ratios (``ratio`` = paper-safe over paper, goal ≤ 1.3; ``ratio_small_cost`` =
the smaller cost critic's over paper), and ``ratio_total`` / ``ratio_small_cost_total``, the
same over both populations' summed step times.

    python benchmarks/constrained_training.py [--episodes 3] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

from skyshield.agents.algorithms import make_spec
from skyshield.agents.trainer import train
from skyshield.config import PRESETS

POPULATIONS = {
    "ensemble": [("ddpg", None)] + [("ar-ddpg", a) for a in (0.1, 0.2, 0.3, 0.4, 0.5)],
    "baselines": [("pr-mdp", None), ("nr-mdp", None), ("adv-ddpg", None)],
}


SETTINGS = {
    "paper": ("paper", {}),
    "paper-safe": ("paper-safe", {}),
    "small-cost": ("paper-safe", {"cost_hidden": (64, 64)}),
}


def timed(setting: str, members, episodes: int) -> float:
    preset, changes = SETTINGS[setting]
    config = PRESETS[preset].replace(
        episodes=episodes, exploration_episodes=1, eval_episodes=0, checkpoint_every=0, **changes
    )
    specs = [make_spec(name, 0, alpha) for name, alpha in members]
    start = time.perf_counter()
    results = train(specs, config)
    return (time.perf_counter() - start) / max(r.env_steps for r in results)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(1)
    out: dict[str, object] = {"episodes": args.episodes, "repeats": args.repeats}
    totals = dict.fromkeys(SETTINGS, 0.0)
    for name, members in POPULATIONS.items():
        times: dict[str, list[float]] = {k: [] for k in SETTINGS}
        for _ in range(args.repeats + 1):
            for setting in SETTINGS:
                times[setting].append(timed(setting, members, args.episodes))
        medians = {k: statistics.median(v[1:]) for k, v in times.items()}
        out[name] = {
            "paper_ms": round(1e3 * medians["paper"], 3),
            "paper_safe_ms": round(1e3 * medians["paper-safe"], 3),
            "small_cost_ms": round(1e3 * medians["small-cost"], 3),
            "ratio": round(medians["paper-safe"] / medians["paper"], 3),
            "ratio_small_cost": round(medians["small-cost"] / medians["paper"], 3),
        }
        for k in totals:
            totals[k] += medians[k]
    out["ratio_total"] = round(totals["paper-safe"] / totals["paper"], 3)
    out["ratio_small_cost_total"] = round(totals["small-cost"] / totals["paper"], 3)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
