"""Recompute every committed summary table and report under this repository's statistics,
from the committed episode rows (nothing is flown again).

    python docs/results/restate.py

* `paper-3seeds/`: `results/summary.csv`, `report.md` / `report.html` and the figures drawn
  from the rows (`skyshield report docs/results/paper-3seeds`; the trajectory and learning
  curve figures, which need weights and training logs, are kept);
* the shield evaluations beside it (`paper-3seeds/shield/{test,test-nominal,realistic}`,
  `paper-safe-3seeds/shield`) and the online mode's rows (`paper-3seeds/online`): their
  `summary.csv`, the settings each was flown with (`shield.json`), and the run-time
  assurance sections (`*.md`) with each file's own preamble kept;
* `paper-safe-3seeds/comparison.md` (`compare.py` on the new summaries).

A folder pooled with `skyshield report RUN RUN --out DIR` is rewritten by `skyshield report
DIR` like any run.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
#: The first generated line of a run-time assurance section (what comes before it is the
#: file's own preamble).
SECTION_START = "Every method also flies behind the run-time assurance shield"
#: The nominal shield: the levels before the reachable sets, the escape and the protection
#: level (its rows were flown with the defaults of that time, these settings today).
NOMINAL = {"reach_steps": 0, "escape": False, "protection_level": False}
#: ``page: (rows folder, the settings the rows were flown with, as changes to ShieldConfig())``
SHIELD_SECTIONS = {
    HERE / "paper-3seeds/shield/test.md": (HERE / "paper-3seeds/shield/test", {}),
    HERE / "paper-3seeds/shield/test-nominal.md": (
        HERE / "paper-3seeds/shield/test-nominal",
        NOMINAL,
    ),
    HERE / "paper-3seeds/shield/realistic.md": (HERE / "paper-3seeds/shield/realistic", NOMINAL),
    HERE / "paper-safe-3seeds/shield/test.md": (HERE / "paper-safe-3seeds/shield", {}),
}


def shield_markdown(page: Path, rows_folder: Path, settings: dict) -> Path:
    """``page`` with its run-time assurance section written again from ``rows_folder``,
    naming the shield ``settings`` it was flown with."""
    from skyshield.io import read_csv_rows as read_rows
    from skyshield.evaluation.report import _markdown, parse_rows, shield_section
    from skyshield.io import atomic_write_text

    rows = parse_rows(read_rows(rows_folder / "episodes.csv"))
    summary = parse_rows(read_rows(rows_folder / "summary.csv"))
    seeds = len({r["training_seed"] for r in rows})
    text = page.read_text()
    if SECTION_START not in text:
        raise SystemExit(f"{page}: no run-time assurance section to replace")
    preamble = text[: text.index(SECTION_START)]
    blocks = shield_section(rows, summary, seeds, settings)
    return atomic_write_text(page, preamble + _markdown(blocks[1:], page.parent))


def main() -> None:
    from skyshield.evaluation.pool import regenerate_report, resummarize

    print(regenerate_report(HERE / "paper-3seeds"))
    print(resummarize(HERE / "paper-3seeds/online"))
    sys.path.insert(0, str(HERE / "paper-3seeds/shield"))
    from evaluate_shield import write_settings

    for page, (folder, changes) in SHIELD_SECTIONS.items():
        resummarize(folder)
        settings = json.loads(write_settings(folder, **changes).read_text())
        print(shield_markdown(page, folder, settings))
    subprocess.run(
        [
            sys.executable,
            str(HERE / "paper-safe-3seeds/compare.py"),
            str(HERE / "paper-3seeds/shield/test"),
            str(HERE / "paper-safe-3seeds/shield"),
        ],
        check=True,
    )


if __name__ == "__main__":
    main()
