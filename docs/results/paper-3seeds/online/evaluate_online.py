"""The seven `online`-mode meta-policies of the three-seed run, on the same cells and episodes.

The committed run evaluated the paper's `calibrated` mode only. This script flies the
`online` meta-policies of the same trained ensembles and calibrations (from
`models/paper-3seeds`) under the same attack cells, threat models, episodes and attack seeds
(`1000·training seed + cell`), so its rows are paired with `../results/episodes.csv.gz`:

    python docs/results/paper-3seeds/online/evaluate_online.py   # ≈ 30 min on 2 cores
"""

import json
import sys
import time
from pathlib import Path

ROOT = Path(sys.argv[1]) if len(sys.argv) > 1 else Path("models/paper-3seeds")
OUT = Path(sys.argv[2]) if len(sys.argv) > 2 else Path("runs/paper-3seeds-online")


def job(root: str, seed: int, cell: int, threat_model: str):
    import torch

    from skyshield.agents.ensemble import load_kept_members
    from skyshield.config import EVAL_PRESETS
    from skyshield.evaluation.harness import evaluate
    from skyshield.evaluation.methods import build_methods
    from skyshield.evaluation.reproduce import attack_cells

    torch.set_num_threads(1)
    ev = EVAL_PRESETS["paper"].replace(modes=("online",))
    base = Path(root) / f"seed{seed}"
    reference, members, _ = load_kept_members(base / "ensemble")
    posteriors = json.loads((base / "calibration" / "calibration.json").read_text())["posteriors"]
    methods = build_methods(reference, members, {}, posteriors, ev, seed)
    methods = {k: v for k, v in methods.items() if k.startswith("meta ")}
    threat_models = (threat_model,) if threat_model in ev.threat_models else ev.threat_models
    return evaluate(methods, [attack_cells(ev)[cell]],
                    [ev.episode_seed + k for k in range(ev.episodes)], scenario=ev.scenario,
                    surrogate=reference, threat_models=threat_models, training_seed=seed,
                    attack_seed=seed * 1000 + cell)


def main() -> None:
    from skyshield.config import EVAL_PRESETS
    from skyshield.evaluation.harness import write_results
    from skyshield.evaluation.reproduce import evaluation_jobs
    from skyshield.parallel import make_executor

    jobs = [(job, (str(ROOT), s, c, tm)) for s in (0, 1, 2)
            for c, tm in evaluation_jobs(EVAL_PRESETS["paper"])]
    pool = make_executor("local", 2)
    start = time.perf_counter()
    try:
        rows = [r for result in pool.map(jobs) for r in result]
    finally:
        pool.close()
    print(write_results(rows, OUT), f"{time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
