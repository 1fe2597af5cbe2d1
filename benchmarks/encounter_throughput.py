"""The safety case's throughput: encounters per second, shielded and unshielded, on 2 cores.

Flies ``--encounters`` encounters of the ``standard`` model's tuning stream with the shipped
meta-policy (``pretrained:meta-dts``), clean, through the safety-case runner itself
(``run_encounters``: shards of ``--shard-size`` on a local pool of ``--workers`` processes,
the planner baseline included as in every run), in the same run, each into a fresh
directory: once unshielded, once behind the shield with its nominal levels only (the
baseline: no reachable sets, no escape, no protection level) and once behind the shield's
defaults (the assured levels). Each figure is that run's encounters over its wall time, the
planner's flights and the summary included; the projection is 10⁵ shielded encounters at the
measured rate.

Prints one JSON line: encounters, workers, unshielded_s, nominal_shield_s, shielded_s,
unshielded_encounters_per_s, nominal_shield_encounters_per_s, shielded_encounters_per_s,
assured_cost (the assured shield's time per encounter over the nominal one's; the goal is
≤ 2), projected_1e5_shielded_s, target_1e5_s (1800: 30 min), meets_target.

    python benchmarks/encounter_throughput.py [--encounters 1000] [--workers 2]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from skyshield.evaluation.encounters import run_encounters
from skyshield.safety import ShieldConfig

TARGET_S = 1800.0


#: The shield with its nominal levels only: the baseline the assured levels are costed on.
NOMINAL = ShieldConfig(reach_steps=0, escape=False, protection_level=False)


def timed_run(
    out: Path,
    encounters: int,
    shard_size: int,
    workers: int,
    shield: bool,
    config: ShieldConfig | None = None,
) -> float:
    start = time.perf_counter()
    run_encounters(
        ["pretrained:meta-dts"],
        out=out,
        shield=shield,
        encounters=encounters,
        shard_size=shard_size,
        workers=workers,
        progress=False,
        shield_config=config,
    )
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--encounters", type=int, default=1000)
    parser.add_argument("--shard-size", type=int, default=500)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        # Untimed: fills every process's Numba cache, so neither run pays the compile.
        timed_run(Path(tmp) / "warm", 4, 2, 1, True)
        sizes = (args.encounters, args.shard_size, args.workers)
        bare = timed_run(Path(tmp) / "bare", *sizes, False)
        nominal = timed_run(Path(tmp) / "nominal", *sizes, True, NOMINAL)
        shielded = timed_run(Path(tmp) / "shielded", *sizes, True)
    # A shielded run also flies the unshielded cells (the risk ratios need them): its
    # shielded share is its time less the unshielded run's.
    shield_only = max(shielded - bare, 1e-9)
    nominal_only = max(nominal - bare, 1e-9)
    rate = args.encounters / shield_only
    projected = 1e5 / rate
    print(
        json.dumps(
            {
                "encounters": args.encounters,
                "workers": args.workers,
                "unshielded_s": round(bare, 2),
                "nominal_shield_s": round(nominal, 2),
                "shielded_s": round(shielded, 2),
                "unshielded_encounters_per_s": round(args.encounters / bare, 2),
                "nominal_shield_encounters_per_s": round(args.encounters / nominal_only, 2),
                "shielded_encounters_per_s": round(rate, 2),
                "assured_cost": round(shield_only / nominal_only, 2),
                "projected_1e5_shielded_s": round(projected, 1),
                "target_1e5_s": TARGET_S,
                "meets_target": projected <= TARGET_S,
            }
        )
    )


if __name__ == "__main__":
    main()
