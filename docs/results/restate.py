"""Recompute every committed summary table and report under this repository's statistics,
from the committed episode rows (nothing is flown again).

    python docs/results/restate.py

* `paper-3seeds/`: `results/summary.csv`, `report.md` / `report.html` and the figures drawn
  from the rows (`skyshield report docs/results/paper-3seeds`; the trajectory and learning
  curve figures, which need weights and training logs, are kept);
* the shield evaluations beside it (`paper-3seeds/shield/{test,test-nominal,realistic}`,
  `paper-safe-3seeds/shield`) and the online mode's rows (`paper-3seeds/online`): their
  `summary.csv`, and the run-time assurance sections (`*.md`) with each file's own preamble
  kept;
* `paper-safe-3seeds/comparison.md` (`compare.py` on the new summaries).

A folder pooled with `skyshield report RUN RUN --out DIR` is rewritten by `skyshield report
DIR` like any run.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
#: The first generated line of a run-time assurance section (what comes before it is the
#: file's own preamble).
SECTION_START = "Every method also flies behind the run-time assurance shield"
SHIELD_SECTIONS = {
    HERE / "paper-3seeds/shield/test.md": HERE / "paper-3seeds/shield/test",
    HERE / "paper-3seeds/shield/test-nominal.md": HERE / "paper-3seeds/shield/test-nominal",
    HERE / "paper-3seeds/shield/realistic.md": HERE / "paper-3seeds/shield/realistic",
    HERE / "paper-safe-3seeds/shield/test.md": HERE / "paper-safe-3seeds/shield",
}


def shield_markdown(page: Path, rows_folder: Path) -> Path:
    """``page`` with its run-time assurance section written again from ``rows_folder``."""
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
    blocks = shield_section(rows, summary, seeds)
    return atomic_write_text(page, preamble + _markdown(blocks[1:], page.parent))


def main() -> None:
    from skyshield.evaluation.pool import regenerate_report, resummarize

    print(regenerate_report(HERE / "paper-3seeds"))
    print(resummarize(HERE / "paper-3seeds/online"))
    for page, folder in SHIELD_SECTIONS.items():
        resummarize(folder)
        print(shield_markdown(page, folder))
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
