"""The paper protocol, scaled down, on a baseline tree and on this one, in the same run.

``skyshield reproduce --preset paper --seeds 3 --workers W`` is run twice on this machine:
once with the package of a baseline git revision (``--baseline-ref``, checked out into a
temporary ``git worktree`` and put first on ``PYTHONPATH``) and once with the working tree.
Both runs do the same scaled-down work, chosen so that every stage's cost per unit is the full
protocol's:

* training: all 27 agents of the 3 seeds (per seed the DDPG reference, five AR-DDPG members,
  PR-MDP, NR-MDP, AdvDDPG) at paper network sizes, for ``--episodes`` episodes each (one of
  them exploration) instead of 200;
* evaluation: every method at the full 100 episodes per cell (a cell's cost grows less than
  linearly with its episodes, so fewer episodes would not project), on 3 of the 14 jobs per
  seed: clean and PGD at ε = 1.5 under both threat models.

``projected_full_s`` is this tree's full 3-seed protocol estimated from its own stage times:
``train × 200 / episodes + evaluate × 5 + calibrate + report``. Training is linear in the
episodes (exploration episodes, which do no updates, are counted as learning ones, so this
overestimates); 5 is the ratio of the full protocol's evaluation jobs to the ones flown here
when the clean and GNSS jobs are free next to PGD's ten (it is 14 / 3 when every job costs
the same), so the projection is an upper estimate.

Prints one JSON line: baseline_s, ours_s, ratio (baseline over ours), projected_full_s, and
each run's stage times.

    python benchmarks/paper_protocol.py [--baseline-ref REV] [--ours-ref REV] [--episodes 4]

``--ours-ref`` measures a revision instead of the working tree (so that the tree can change
while the benchmark runs).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FULL_EPISODES = 200
#: Full evaluation jobs over the ones flown here (an upper estimate, see the docstring).
EVAL_SCALE = 5.0
EVAL_SET = ["eps=[1.5]", "gnss=false"]


def run(src: Path, out: Path, episodes: int, workers: int) -> dict[str, float]:
    """One scaled-down reproduction with the package in ``src``; the stage wall times."""
    command = [
        sys.executable,
        "-m",
        "skyshield.cli",
        "reproduce",
        "--preset",
        "paper",
        "--seeds",
        "3",
        "--workers",
        str(workers),
        "--out",
        str(out),
        "--set",
        "exploration_episodes=1",
        "--set",
        f"episodes={episodes}",
        "--set",
        "entropy_window=1",
        *(arg for item in EVAL_SET for arg in ("--eval-set", item)),
    ]
    env = {**os.environ, "PYTHONPATH": str(src)}
    start = time.perf_counter()
    subprocess.run(command, check=True, env=env, stdout=subprocess.DEVNULL)
    total = time.perf_counter() - start
    stages = json.loads((out / "stages.json").read_text())
    return {"total": total, **{name: float(s["wall_s"]) for name, s in stages.items()}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline-ref", default="d9fbbe3", help="git revision of the baseline")
    parser.add_argument("--ours-ref", default=None, help="measure a revision, not the tree")
    parser.add_argument("--episodes", type=int, default=4, help="training episodes per agent")
    parser.add_argument("--workers", type=int, default=2, help="parallel jobs (default: 2)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        trees = {"baseline": args.baseline_ref, "ours": args.ours_ref}
        sources = {}
        for name, ref in trees.items():
            if ref is None:
                sources[name] = ROOT / "src"
                continue
            tree = Path(tmp) / name
            subprocess.run(
                ["git", "-C", str(ROOT), "worktree", "add", "--detach", str(tree), ref],
                check=True,
                capture_output=True,
            )
            sources[name] = tree / "src"
        try:
            baseline, ours = (
                run(sources[name], Path(tmp) / f"run-{name}", args.episodes, args.workers)
                for name in ("baseline", "ours")
            )
        finally:
            for name, ref in trees.items():
                if ref is not None:
                    subprocess.run(
                        [
                            "git",
                            "-C",
                            str(ROOT),
                            "worktree",
                            "remove",
                            "--force",
                            str(Path(tmp) / name),
                        ],
                        check=False,
                        capture_output=True,
                    )
    projected = (
        ours["train"] * FULL_EPISODES / args.episodes
        + ours["evaluate"] * EVAL_SCALE
        + ours["calibrate"]
        + ours["report"]
    )
    print(
        json.dumps(
            {
                "benchmark": "paper_protocol",
                "baseline_ref": args.baseline_ref,
                "ours_ref": args.ours_ref or "working tree",
                "episodes": args.episodes,
                "workers": args.workers,
                "baseline_s": round(baseline["total"], 1),
                "ours_s": round(ours["total"], 1),
                "ratio": round(baseline["total"] / ours["total"], 3),
                "projected_full_s": round(projected, 1),
                "baseline_stages_s": {k: round(v, 1) for k, v in baseline.items()},
                "ours_stages_s": {k: round(v, 1) for k, v in ours.items()},
                "target_projected_full_s": 3600,
            }
        )
    )


if __name__ == "__main__":
    main()
