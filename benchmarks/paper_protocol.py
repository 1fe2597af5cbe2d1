"""The paper protocol, scaled down, on a baseline tree and on this one, in the same run.

``skyshield reproduce --preset paper --seeds 3 --workers W`` is run twice on this machine:
once with the package of a baseline git revision (``--baseline-ref``, checked out into a
temporary ``git worktree`` and put first on ``PYTHONPATH``) and once with the working tree.
Both runs do the same scaled-down work, chosen so that every job's cost per unit is the full
protocol's:

* training: all 27 agents of the 3 seeds (per seed the DDPG reference, five AR-DDPG members,
  PR-MDP, NR-MDP, AdvDDPG) at paper network sizes, for ``--episodes`` episodes each (one of
  them exploration) instead of 200;
* calibration as in the paper protocol (value distributions and the condition tables);
* evaluation: every method at the full 100 episodes per cell (a cell's cost grows less than
  linearly with its episodes, so fewer episodes would not project), on 6 of the 14 jobs per
  seed: clean, PGD at ε = 1.5 under both threat models, and the three GNSS cells;
* the three attack campaigns with ``--campaign-replicas`` UAVs each instead of 20–30, and
  once more, on this tree only, with twice as many (the pipeline re-runs only the campaigns
  and the report when just their settings change).

``projected_full_s`` is this tree's full 3-seed protocol planned from its own job times
(``stages.json``'s ``jobs_s``) with the pipeline's own rule (every job starts as soon as its
inputs exist, at most W at a time, by the priorities of ``skyshield.evaluation.reproduce``):

* each training job by its phases, from its members' ``episodes.csv``: its time outside the
  episodes (start-up, the final evaluation) as measured, its exploration and its learning
  phase each scaled by the env steps the full protocol takes in that phase over those the
  scaled run took. The full protocol's steps are those of the committed reference run
  (``models/paper-3seeds``, the same members; the learning phases' steps of the 3-seed run
  of 2026-12-20 were within 2% of them, job by job);
* each evaluation job (each PGD job once per ε of the full protocol) scaled by the steps of
  its episodes: the full protocol's mean steps per episode (a committed full run's
  ``summary.csv``, ``EVAL_REFERENCE``) over the scaled run's, summed over the job's methods.
  Agents trained for a few episodes fly longer episodes than trained ones (18–22% more steps
  in the run of 2026-12-20);
* each campaign job at its campaign's own UAVs from the straight line through its two
  measured sizes (a fixed cost — loading, calibration, the unattacked flights' share — plus
  a cost per UAV); calibration and report as measured.

None of these is exact. A learning step of the scaled run costs less than one of the full
run (3.1 against 3.6 ms per member for an ensemble, measured hours apart; not the update's
own cost, which is the same with a small or a large replay buffer and with trained or fresh
networks), so the training jobs come out about 10% short; a batched flight lasts as long
as its longest episode, which grows with the UAVs, so the campaigns' line underestimates a
little.
``projected_proportional_s`` is the same plan with each campaign job scaled in proportion to
its UAVs (an upper estimate). ``projected_by_episodes_s`` is the earlier rule: each training
job × 200 / episodes (which counts its fixed cost 200 / episodes times, and the first,
longest learning episodes as average ones) and each evaluation job as measured. Checked
against the real run at 0e36dd9 (2685 s, 2026-12-20) with a scaled run of the same code and
the real campaigns' times: the phases and steps 2584 s (−3.8%), the earlier rule 3160 s
(+17.7%). The committed full run is the measured figure.

Before either timed run, each tree runs a ``smoke`` reproduction (not timed) that fills its
Numba cache: a fresh worktree has none, and a kernel's first compile (10–40 s) in a scaled
training job would count 200 / episodes times in the projection.

Prints one JSON line: baseline_s, ours_s, ratio (baseline over ours), projected_full_s,
projected_proportional_s, projected_by_episodes_s, each campaign job's seconds at both
sizes, each run's stage times, each run's training jobs' seconds (``train_jobs_s``) and
their projections (``projected_train_jobs_s``).

    python benchmarks/paper_protocol.py [--baseline-ref REV] [--ours-ref REV] [--episodes 4]

``--ours-ref`` measures a revision instead of the working tree (so that the tree can change
while the benchmark runs).
"""

from __future__ import annotations

import argparse
import csv
import heapq
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from skyshield.config import PRESETS
from skyshield.evaluation.campaign import load_campaign
from skyshield.evaluation.config import EVAL_PRESETS, EvalConfig
from skyshield.evaluation.reproduce import JOB_COST_RANK, attack_cells

ROOT = Path(__file__).resolve().parents[1]
FULL_EPISODES = PRESETS["paper"].episodes  # 200
FULL_EPS = EVAL_PRESETS["paper"].eps  # the paper's five PGD budgets
#: The committed full 3-seed run whose training logs give the full protocol's env steps.
REFERENCE_RUN = ROOT / "models" / "paper-3seeds"
#: A full run's summary (the 3-seed protocol at 0e36dd9, both meta-policy modes), whose mean
#: steps per episode give the full evaluation's.
EVAL_REFERENCE = ROOT / "benchmarks" / "data" / "paper-protocol-summary.csv"


def warm_up(src: Path, out: Path, workers: int) -> None:
    """A ``smoke`` reproduction with the package in ``src``, not timed: it compiles every
    Numba kernel the protocol uses into that tree's cache (a fresh worktree has none), as
    the first run on a machine does once, so that the scaled run, whose training jobs the
    projection multiplies by 200 / episodes, does not count a one-off compile 50 times."""
    command = [sys.executable, "-m", "skyshield.cli", "reproduce", "--preset", "smoke"]
    command += ["--seeds", "1", "--workers", str(workers), "--out", str(out)]
    env = {**os.environ, "PYTHONPATH": str(src)}
    subprocess.run(command, check=True, env=env, stdout=subprocess.DEVNULL)


def run(src: Path, out: Path, episodes: int, workers: int, replicas: int) -> dict:
    """One scaled-down reproduction with the package in ``src``: its total and stage wall
    times, and ``stages.json`` itself."""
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
        "--eval-set",
        "eps=[1.5]",
        "--eval-set",
        f"campaign_replicas={replicas}",
    ]
    env = {**os.environ, "PYTHONPATH": str(src)}
    start = time.perf_counter()
    subprocess.run(command, check=True, env=env, stdout=subprocess.DEVNULL)
    total = time.perf_counter() - start
    stages = json.loads((out / "stages.json").read_text())
    return {
        "total": total,
        "stages": {name: float(s["wall_s"]) for name, s in stages.items()},
        "raw": stages,
    }


def campaign_at(uavs: int, replicas: int, seconds: float, doubled: float | None) -> float:
    """A campaign job's seconds at ``uavs`` UAVs from its times at ``replicas`` UAVs and (if
    measured) at twice as many: the straight line through both, or, with one size or a
    line that does not rise (timing noise), the time scaled in proportion to the UAVs."""
    if doubled is None or doubled <= seconds:
        return seconds * uavs / replicas
    per_uav = (doubled - seconds) / replicas
    return seconds + per_uav * (uavs - replicas)


def phases(job_dir: Path) -> dict | None:
    """A training job's phases from its members' ``episodes.csv`` (``job_dir``:
    ``seed0/ensemble``, …): env steps summed over the members in exploration and in learning,
    and the job's clock (``wall_s``, from the start of its training loop) when its last member
    ended exploration and when its last episode ended. None without logs."""
    logs = sorted(job_dir.glob("*/episodes.csv"))
    if not logs:
        return None
    steps = {"exploration": 0, "learning": 0}
    explored, ended = 0.0, 0.0
    for log in logs:
        with log.open(newline="") as f:
            rows = list(csv.DictReader(f))
        for row in rows:
            phase = "exploration" if row["phase"] == "exploration" else "learning"
            steps[phase] += int(row["steps"])
            if phase == "exploration":
                explored = max(explored, float(row["wall_s"]))
            ended = max(ended, float(row["wall_s"]))
    return {**steps, "explored_s": explored, "ended_s": ended}


def train_job_at_full(seconds: float, scaled: dict, full: dict) -> float:
    """A training job's full-protocol seconds from its scaled run (``seconds`` and
    :func:`phases`) and the full protocol's :func:`phases` (see the module docstring)."""
    outside = max(seconds - scaled["ended_s"], 0.0)
    exploration = scaled["explored_s"] * full["exploration"] / scaled["exploration"]
    learning = (scaled["ended_s"] - scaled["explored_s"]) * full["learning"] / scaled["learning"]
    return outside + exploration + learning


class EpisodeSteps:
    """How much longer (or shorter) the full protocol's evaluation episodes are than a scaled
    run's: its agents trained for a few episodes fly other paths than trained ones (18–22%
    more steps per episode in the run of 2026-12-20), and an evaluation job's time follows
    its episodes' steps."""

    def __init__(self, scaled_run: Path) -> None:
        config = json.loads((scaled_run / "run.json").read_text())["eval"]
        self.cells = attack_cells(EvalConfig.from_dict(config))
        self.scaled = self._mean_steps(scaled_run / "results" / "episodes.csv", per_seed=True)
        self.full = self._mean_steps(EVAL_REFERENCE, per_seed=False)

    @staticmethod
    def _mean_steps(table: Path, per_seed: bool) -> dict[tuple, float]:
        """Mean steps per episode by ``(seed, method, attack, eps, threat model)`` from a
        run's ``episodes.csv`` (``per_seed``), or by ``(method, …)`` from a ``summary.csv``."""
        sums: dict[tuple, list[float]] = {}
        with table.open(newline="") as f:
            for row in csv.DictReader(f):
                cell = (row["method"], row["attack"], float(row["eps"]), row["threat_model"])
                if per_seed:
                    entry = sums.setdefault((int(row["training_seed"]), *cell), [0.0, 0.0])
                    entry[0] += float(row["steps"])
                    entry[1] += 1
                else:
                    sums[cell] = [float(row["steps_mean"]), 1.0]
        return {key: total / count for key, (total, count) in sums.items()}

    def ratio(self, seed: int, cell: int, threat_model: str, eps: float | None) -> float:
        """The full protocol's steps over the scaled run's, summed over the methods of
        evaluation job ``(seed, cell, threat_model)``, at budget ``eps`` (None: the cell's)."""
        spec = self.cells[cell]
        full_eps = spec.eps if eps is None else eps
        scaled = full = 0.0
        for (s, method, attack, budget, tm), steps in self.scaled.items():
            if (s, attack, budget, tm) != (seed, spec.attack, spec.eps, threat_model):
                continue
            reference = self.full.get((method, attack, full_eps, tm))
            if reference is not None:
                scaled, full = scaled + steps, full + reference
        if not scaled:
            raise SystemExit(f"no episodes to compare for evaluation job {seed}/{cell}")
        return full / scaled


def full_protocol_jobs(
    stages: dict,
    episodes: int,
    replicas: int,
    doubled: dict | None = None,
    scaled_run: Path | None = None,
) -> list[tuple]:
    """The full protocol's jobs ``(key, seconds, after, priority)`` from a scaled run's
    ``jobs_s`` (see the module docstring); ``doubled``: the campaign jobs' ``jobs_s`` at
    twice the UAVs; ``scaled_run``: the scaled run's directory, whose training logs project
    each training job by its phases and whose episodes scale each evaluation job by their
    steps (without: training × 200 / episodes, evaluation as measured)."""
    jobs_s = {name: stages[name].get("jobs_s", {}) for name in stages}
    if not jobs_s.get("train") or not jobs_s.get("evaluate"):
        raise SystemExit("the measured tree records no job times (stages.json: jobs_s)")
    jobs = []
    for key, seconds in jobs_s["train"].items():  # "ensemble/0"
        kind, seed = key.split("/")
        rank = 0 if kind == "ensemble" else 1
        if scaled_run is None:
            projected = seconds * FULL_EPISODES / episodes
        else:
            job_dir = Path(f"seed{seed}") / kind
            scaled, full = phases(scaled_run / job_dir), phases(REFERENCE_RUN / job_dir)
            if not (scaled and full and scaled["exploration"] and scaled["learning"]):
                raise SystemExit(f"no training logs of both phases to project {key} from")
            projected = train_job_at_full(seconds, scaled, full)
        jobs.append((("train", kind, seed), projected, (), (0, rank, int(seed))))
    for seed, seconds in jobs_s.get("calibrate", {}).items():
        after = (("train", "ensemble", seed),)
        jobs.append((("calibrate", seed), seconds, after, (1, 0, int(seed))))
    episode_steps = EpisodeSteps(scaled_run) if scaled_run is not None else None
    for key, seconds in jobs_s["evaluate"].items():  # "0/2/white-box"
        seed, cell, tm = key.split("/")
        after = (("calibrate", seed), ("train", "baselines", seed))
        copies = len(FULL_EPS) if tm in ("grey-box", "white-box") else 1
        for k in range(copies):
            priority = (2, JOB_COST_RANK[tm], int(seed))
            full = seconds
            if episode_steps is not None:
                full *= episode_steps.ratio(
                    int(seed), int(cell), tm, FULL_EPS[k] if copies > 1 else None
                )
            jobs.append((("evaluate", seed, cell, tm, k), full, after, priority))
    for key, seconds in jobs_s.get("campaign", {}).items():  # "paper-grid/0"
        name, seed = key.split("/")
        uavs = load_campaign(name).replicas  # the campaign's own UAVs
        full = campaign_at(uavs, replicas, seconds, (doubled or {}).get(key))
        after = (("calibrate", seed),)
        priority = (2, JOB_COST_RANK["campaign"], int(seed))
        jobs.append((("campaign", name, seed), full, after, priority))
    return jobs


def plan(jobs: list[tuple], workers: int) -> float:
    """The makespan of ``jobs`` on ``workers`` workers under the pipeline's rule."""
    order = {key: i for i, (key, *_rest) in enumerate(jobs)}
    waiting = {key: (seconds, after, priority) for key, seconds, after, priority in jobs}
    done: set = set()
    running: list[tuple[float, int, tuple]] = []  # (end time, tie-break, key)
    now = 0.0
    while waiting or running:
        ready = sorted(
            (k for k, (_, after, _) in waiting.items() if all(d in done for d in after)),
            key=lambda k: (waiting[k][2], order[k]),
        )
        for key in ready[: workers - len(running)]:
            seconds = waiting.pop(key)[0]
            heapq.heappush(running, (now + seconds, order[key], key))
        if not running:
            raise SystemExit(f"unplannable jobs: {sorted(map(str, waiting))}")
        now, _, key = heapq.heappop(running)
        done.add(key)
    return now


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--baseline-ref", default="9426752", help="git revision of the baseline (default 9426752)"
    )
    parser.add_argument("--ours-ref", default=None, help="measure a revision, not the tree")
    parser.add_argument("--episodes", type=int, default=4, help="training episodes per agent")
    parser.add_argument("--workers", type=int, default=2, help="parallel jobs (default: 2)")
    parser.add_argument(
        "--campaign-replicas", type=int, default=4, help="UAVs per campaign (default: 4)"
    )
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
            for name in ("baseline", "ours"):
                warm_up(sources[name], Path(tmp) / f"warm-{name}", args.workers)
            baseline, ours = (
                run(
                    sources[name],
                    Path(tmp) / f"run-{name}",
                    args.episodes,
                    args.workers,
                    args.campaign_replicas,
                )
                for name in ("baseline", "ours")
            )
            # The campaigns once more at twice the UAVs (the rest of the run is kept).
            raw = ours["raw"]
            again = run(
                sources["ours"],
                Path(tmp) / "run-ours",
                args.episodes,
                args.workers,
                2 * args.campaign_replicas,
            )
            doubled = again["raw"].get("campaign", {}).get("jobs_s", {})
            scaled_run = Path(tmp) / "run-ours"  # its training logs, before the directory goes
            replicas = args.campaign_replicas
            jobs = full_protocol_jobs(raw, args.episodes, replicas, doubled, scaled_run)
            single = full_protocol_jobs(raw, args.episodes, replicas, None, scaled_run)
            by_episodes = full_protocol_jobs(raw, args.episodes, replicas, doubled)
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
    report_s = float(raw.get("report", {}).get("wall_s", 0.0))
    projected = plan(jobs, args.workers) + report_s
    proportional = plan(single, args.workers) + report_s  # campaigns ∝ their UAVs
    episodes_rule = plan(by_episodes, args.workers) + report_s  # training × 200 / episodes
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
                "projected_proportional_s": round(proportional, 1),
                "projected_by_episodes_s": round(episodes_rule, 1),
                "projected_train_jobs_s": {
                    "/".join(key[1:]): round(seconds, 1)
                    for key, seconds, *_ in jobs
                    if key[0] == "train"
                },
                "campaign_replicas": args.campaign_replicas,
                "campaign_jobs_s": {
                    key: [round(seconds, 1), round(doubled.get(key, float("nan")), 1)]
                    for key, seconds in raw.get("campaign", {}).get("jobs_s", {}).items()
                },
                "baseline_stages_s": {k: round(v, 1) for k, v in baseline["stages"].items()},
                "ours_stages_s": {k: round(v, 1) for k, v in ours["stages"].items()},
                "train_jobs_s": {
                    name: {k: round(v, 1) for k, v in run_["raw"]["train"]["jobs_s"].items()}
                    for name, run_ in (("baseline", baseline), ("ours", ours))
                },
                "projected_jobs": len(jobs),
                "target_projected_full_s": 3600,
            }
        )
    )


if __name__ == "__main__":
    main()
