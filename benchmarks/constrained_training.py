"""Training cost of the constrained learners (``paper-safe``) against the paper's (``paper``).

One seed's ensemble population (the DDPG reference and five AR-DDPG members, α 0.1 … 0.5)
and its baselines population (PR-MDP, NR-MDP, AdvDDPG), at paper sizes (3 × 128 networks,
batch 128, one update per env step, one env per member), each trained for ``--episodes``
episodes (one of them exploration) with the ``paper`` and with the ``paper-safe`` settings,
alternately, ``--repeats`` times, in this one process. A constrained gradient step adds the
cost critic's gradient and Adam step and the players' gradients of ``J_c``; acting and the
env are the same. The learned policies fly episodes of other lengths, so the measure is the
training loop's wall time per loop step (every member steps its env and updates once per
loop step; the loop runs as many steps as its longest member), start-up included; the
first pair also compiles, so the ratio uses the medians of the later ones.

Prints one JSON line: per population the median milliseconds per loop step of each setting
and their ratio (``ratio`` = paper-safe over paper; goal ≤ 1.3), and ``ratio_total``, the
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


def timed(preset: str, members, episodes: int) -> float:
    config = PRESETS[preset].replace(
        episodes=episodes, exploration_episodes=1, eval_episodes=0, checkpoint_every=0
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
    totals = {"paper": 0.0, "paper-safe": 0.0}
    for name, members in POPULATIONS.items():
        times: dict[str, list[float]] = {"paper": [], "paper-safe": []}
        for _ in range(args.repeats + 1):
            for preset in ("paper", "paper-safe"):
                times[preset].append(timed(preset, members, args.episodes))
        medians = {k: statistics.median(v[1:]) for k, v in times.items()}
        out[name] = {
            "paper_ms": round(1e3 * medians["paper"], 3),
            "paper_safe_ms": round(1e3 * medians["paper-safe"], 3),
            "ratio": round(medians["paper-safe"] / medians["paper"], 3),
        }
        for k in totals:
            totals[k] += medians[k]
    out["ratio_total"] = round(totals["paper-safe"] / totals["paper"], 3)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
