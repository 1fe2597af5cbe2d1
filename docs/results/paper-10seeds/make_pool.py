"""Pool the paper preset's two runs into this folder: seeds 0–2 (docs/results/paper-3seeds)
and seeds 3–9 (``runs/paper-seeds3-9``, not committed: its rows are in this folder).

    skyshield reproduce --preset paper --seeds 7 --first-seed 3 --workers 2 \\
        --out runs/paper-seeds3-9
    python docs/results/paper-10seeds/make_pool.py
    python docs/results/paper-10seeds/stability.py

The three-seed run evaluated the meta-policies in the calibrated mode only and flew the
online mode afterwards, on the same agents, cells, episodes and attack seeds
(``paper-3seeds/online/``); the seven-seed run evaluated both modes in its own evaluation.
So the three-seed run is staged with its online rows added to its episode rows (its
``run.json`` then names both modes, as the other run's does) before ``skyshield report``'s
pooling (:func:`skyshield.evaluation.pool.pool_runs`) stacks the two. Everything else is
the runs' own files.
"""

from __future__ import annotations

import json
import shutil
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[2]
THREE = REPO / "docs" / "results" / "paper-3seeds"


def stage_three_seeds(into: Path) -> Path:
    """paper-3seeds as a run directory whose rows include its online-mode rows."""
    from skyshield.evaluation.pool import write_rows
    from skyshield.io import atomic_write_text, read_csv_rows

    into.mkdir(parents=True)
    for name in ("seed0", "seed1", "seed2", "campaigns", "figures"):
        shutil.copytree(THREE / name, into / name)
    (into / "results").mkdir()
    rows = read_csv_rows(THREE / "results" / "episodes.csv")
    online = read_csv_rows(THREE / "online" / "episodes.csv")
    if list(rows[0]) != list(online[0]):
        raise SystemExit("the online rows have other columns than the main table's")
    write_rows(into / "results" / "episodes.csv", [*rows, *online])
    run = json.loads((THREE / "run.json").read_text())
    run["eval"]["modes"] = ["calibrated", "online"]
    atomic_write_text(into / "run.json", json.dumps(run, indent=2) + "\n")
    return into


def main() -> None:
    from skyshield.evaluation.pool import pool_runs

    seven = Path(sys.argv[1]) if len(sys.argv) > 1 else REPO / "runs" / "paper-seeds3-9"
    with tempfile.TemporaryDirectory() as tmp:
        staged = stage_three_seeds(Path(tmp) / "paper-3seeds")
        report = pool_runs([staged, seven], HERE)
    run = json.loads((HERE / "run.json").read_text())
    run["pooled_from"][0]["run"] = (
        "docs/results/paper-3seeds (its results/ rows and its online/ rows, the online mode "
        "flown afterwards on the same agents, episodes and attack seeds)"
    )
    run["pooled_from"][1]["run"] = "runs/paper-seeds3-9 (its rows are in this folder)"
    (HERE / "run.json").write_text(json.dumps(run, indent=2) + "\n")
    from skyshield.evaluation.pool import regenerate_report

    regenerate_report(HERE)  # the report names the sources as run.json now does
    print(report)


if __name__ == "__main__":
    main()
