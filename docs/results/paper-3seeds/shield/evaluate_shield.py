"""Every method of the three-seed run behind the run-time assurance shield (the shield's goal).

Flies each method of `models/paper-3seeds` (DDPG, the five AR-DDPG members, PR-MDP, NR-MDP,
AdvDDPG, the fixed IFDS planner and the paper's meta-policy, DTS in calibrated mode) alone and
behind `ShieldConfig()` — the shield's defaults, some of them decided after a look at these
episodes (TUNING.md) — on 100 episodes per cell
and seed, with the same episodes and attack seeds (`1000·training seed + cell`) as the main
table:

* the paper's `test` scenario: clean, PGD-50 at ε 1.0 and 2.5, grey-box (DDPG surrogate) and
  white-box (each method's own networks; for the meta-policy, the acting member);
* the `realistic` scenario (sensor noise, wind, stale and lost intruder reports, the onboard
  sensor; every flight with the plausibility check on the reports): clean and PGD-50 ε 2.5,
  both threat models.

    python docs/results/paper-3seeds/shield/evaluate_shield.py [test|realistic|all]
    python docs/results/paper-3seeds/shield/evaluate_shield.py report   # the sections only

writes `runs/paper-3seeds-shield/<scenario>/results/{episodes,summary}.csv` and
`<scenario>.md`, the report's run-time assurance section (the goal judged on those rows).
`--models DIR --out DIR` flies another three-seed run's models (a `reproduce` output
directory, e.g. the constrained `paper-safe` preset's) on the same cells; `--cells 0,5`
flies only some of them (clean and PGD ε 2.5).
"""

import argparse
import json
import time
from pathlib import Path

ROOT = Path("models/paper-3seeds")
OUT = Path("runs/paper-3seeds-shield")
CELLS = {"test": (0, 2, 5), "realistic": (0, 5)}  # indices into attack_cells: none, ε 1.0, ε 2.5


def seed_methods(seed: int, root: Path = ROOT):
    """The evaluation config and one training seed's methods by label, with its DDPG
    reference (the grey-box surrogate), on one torch thread."""
    import torch

    from skyshield.agents.ensemble import load_kept_members
    from skyshield.evaluation.config import EVAL_PRESETS
    from skyshield.evaluation.methods import build_methods, load_baselines

    torch.set_num_threads(1)
    ev = EVAL_PRESETS["paper"].replace(modes=("calibrated",), samplers=("dts",))
    base = root / f"seed{seed}"
    reference, members, _ = load_kept_members(base / "ensemble")
    calibration = json.loads((base / "calibration" / "calibration.json").read_text())
    posteriors = {"dts": calibration["posteriors"]["dts"]}
    baselines = load_baselines(base / "baselines", ev.baselines)
    return ev, build_methods(reference, members, baselines, posteriors, ev, seed), reference


def job(scenario: str, seed: int, cell: int, threat_model: str, root: str = str(ROOT)):
    from skyshield.evaluation.harness import evaluate
    from skyshield.evaluation.reproduce import attack_cells
    from skyshield.safety import ShieldConfig
    from skyshield.safety.plausibility import TrackPlausibility

    ev, methods, reference = seed_methods(seed, Path(root))
    threat_models = (threat_model,) if threat_model in ev.threat_models else ev.threat_models
    return evaluate(
        methods,
        [attack_cells(ev)[cell]],
        [ev.episode_seed + k for k in range(ev.episodes)],
        scenario=scenario,
        surrogate=reference,
        threat_models=threat_models,
        training_seed=seed,
        attack_seed=seed * 1000 + cell,
        shield=ShieldConfig(),
        track_check=TrackPlausibility() if scenario == "realistic" else None,
    )


def report(scenario: str, out: Path = OUT) -> Path:
    """The report's run-time assurance section for one scenario's rows."""
    from skyshield.evaluation.report import _markdown, _read_csv, shield_section
    from skyshield.io import atomic_write_text

    results = out / scenario / "results"
    rows = _read_csv(results / "episodes.csv")
    summary = _read_csv(results / "summary.csv")
    settings = json.loads((results / "shield.json").read_text())
    blocks = shield_section(rows, summary, 3, settings)
    path = out / f"{scenario}.md"
    title = f"# Run-time assurance, `{scenario}` scenario, three training seeds\n\n"
    atomic_write_text(path, title + _markdown(blocks[1:], out))
    return path


def write_settings(folder: Path, **changes) -> Path:
    """``shield.json``: the shield settings the rows were flown with (``ShieldConfig()`` with
    ``changes``), which the section prints."""
    import dataclasses

    from skyshield.io import atomic_write_text
    from skyshield.safety import ShieldConfig

    config = dataclasses.asdict(ShieldConfig().replace(**changes))
    return atomic_write_text(folder / "shield.json", json.dumps(config, indent=2) + "\n")


def main() -> None:
    from skyshield.evaluation.config import EVAL_PRESETS
    from skyshield.evaluation.harness import write_results
    from skyshield.evaluation.reproduce import evaluation_jobs
    from skyshield.parallel import make_executor

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("which", nargs="?", default="all", choices=[*CELLS, "all", "report"])
    parser.add_argument("--models", type=Path, default=ROOT, help="a three-seed run's models")
    parser.add_argument("--out", type=Path, default=OUT, help="where the results go")
    parser.add_argument(
        "--cells",
        type=lambda text: tuple(int(c) for c in text.split(",")),
        default=None,
        help="indices into the preset's attack cells (default per scenario: test 0,2,5)",
    )
    args = parser.parse_args()
    which, out = args.which, args.out
    if which == "report":
        for scenario in CELLS:
            if (out / scenario / "results" / "episodes.csv").is_file():
                print(report(scenario, out))
        return
    scenarios = list(CELLS) if which == "all" else [which]
    ev = EVAL_PRESETS["paper"]
    pool = make_executor("local", 2)
    try:
        for scenario in scenarios:
            jobs = [
                (job, (scenario, s, c, tm, str(args.models)))
                for s in (0, 1, 2)
                for c, tm in evaluation_jobs(ev)
                if c in (args.cells or CELLS[scenario])
            ]
            start = time.perf_counter()
            rows = [r for result in pool.map(jobs) for r in result]
            print(write_results(rows, out / scenario), f"{time.perf_counter() - start:.0f} s")
            write_settings(out / scenario / "results")
            print(report(scenario, out))
    finally:
        pool.close()


if __name__ == "__main__":
    main()
