"""Tuning episodes for the shield's settings on `realistic`, kept apart from the evaluation.

Flies every method of `models/paper-3seeds` (as `evaluate_shield.py` builds them) behind
`ShieldConfig(**overrides)`, clean, in the `realistic` scenario with the plausibility check on,
on episode seeds from `--seed-base` (100 000 or 700 000; the evaluation's are 1 000 000
onwards, so nothing here is tuned on them). Prints one JSON line per setting: conflicted
episodes per method (summed over the three training seeds), the mean reward per method, and
the episode seeds of the conflicts with how many flights each had (the three training
seeds' agents fly the same episodes, so conflicts cluster on a few hard ones).

    python docs/results/paper-3seeds/shield/tune_shield.py --episodes 200 --seed-base 100000 \
        '{}' '{"stale_closing_time": 0.3}'
"""

import argparse
import collections
import json
import sys
import time

from evaluate_shield import seed_methods


def job(seed: int, episodes: int, seed_base: int, overrides: dict):
    import numpy as np

    from skyshield.rollout import rollout
    from skyshield.safety import ShieldConfig, ShieldedPolicy
    from skyshield.safety.plausibility import TrackPlausibility

    _, methods, _ = seed_methods(seed)
    seeds = [seed_base + k for k in range(episodes)]
    out = {}
    for label, policy in methods.items():
        flown = ShieldedPolicy(policy, ShieldConfig(**overrides))
        episodes_ = rollout(flown, "realistic", seeds, track_check=TrackPlausibility())[0]
        out[label] = (
            [e.seed for e in episodes_ if not e.conflict_free],
            float(np.mean([e.total_reward for e in episodes_])),
        )
    return overrides, seed, out


def main() -> None:
    from skyshield.parallel import make_executor

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("settings", nargs="*", default=["{}"], help="ShieldConfig overrides")
    parser.add_argument("--episodes", type=int, default=200, help="per training seed")
    parser.add_argument("--seed-base", type=int, default=100_000)
    args = parser.parse_args()
    if args.seed_base + args.episodes > 1_000_000:
        parser.error("tuning episodes must stay below the evaluation's seeds (1 000 000)")
    settings = [json.loads(a) for a in args.settings]
    episodes = args.episodes
    pool = make_executor("local", 2)
    start = time.perf_counter()
    try:
        results = pool.map(
            [(job, (s, episodes, args.seed_base, o)) for o in settings for s in (0, 1, 2)]
        )
    finally:
        pool.close()
    for overrides in settings:
        mine = [r for o, _, r in results if o == overrides]
        labels = list(mine[0])
        print(
            json.dumps(
                {
                    "setting": overrides,
                    "seed_base": args.seed_base,
                    "episodes_per_method": 3 * episodes,
                    "conflicted": {m: sum(len(r[m][0]) for r in mine) for m in labels},
                    "total_conflicted": sum(len(r[m][0]) for r in mine for m in labels),
                    "reward": {m: round(sum(r[m][1] for r in mine) / 3, 2) for m in labels},
                    "by_episode": collections.Counter(
                        e for r in mine for m in labels for e in r[m][0]
                    ).most_common(),
                }
            )
        )
    print(f"{time.perf_counter() - start:.0f} s", file=sys.stderr)


if __name__ == "__main__":
    main()
