"""Pool reproductions over other training seeds into one run directory, and regenerate a
run's report.

``reproduce --seeds N --first-seed K`` trains and evaluates seeds K … K+N−1; runs of the same
preset and settings over disjoint seeds flew the same test episodes and the same campaigns,
so their rows stack: :func:`pool_runs` writes a run directory holding every seed (the
episode rows, the summary recomputed over all seeds, each seed's training manifest and
calibration, the campaigns pooled) and its report, judged on all the seeds together.
``run.json`` records where each seed came from (``pooled_from``), with the code version
that trained it: runs made by different versions of the code are pooled only if they
declare the same settings, and the report says which versions they were.

:func:`regenerate_report` writes a run's report again from its files with the current rules
and its summary table (a committed result folder, which keeps ``*.csv.gz`` files and no
weights: figures whose inputs are absent are kept from the earlier report).
"""

from __future__ import annotations

import csv
import io
import json
import math
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from skyshield.errors import ConfigError
from skyshield.io import atomic_write_csv, atomic_write_text
from skyshield.io import read_csv_rows as read_rows

#: Per-seed files a report reads (relative to ``seed<k>/``), copied when pooling.
SEED_FILES = (
    "ensemble/manifest.json",
    "ensemble/*/episodes.csv",
    "calibration/*.json",
    "calibration/*.csv",
    "calibration/*.png",
)


def _run_json(run: Path) -> dict[str, Any]:
    path = Path(run) / "run.json"
    if not path.is_file():
        raise ConfigError(f"'{run}' is not a reproduction (no run.json)")
    return json.loads(path.read_text())


def _settings(run: dict[str, Any]) -> dict[str, Any]:
    """The declared settings with today's defaults filled in for fields a run written by
    older code does not name."""
    from skyshield.config import TrainConfig
    from skyshield.evaluation.config import EvalConfig

    return {
        "preset": run.get("preset"),
        "train": TrainConfig.from_dict(run["train"], where="run.json train").to_dict(),
        "eval": EvalConfig.from_dict(run["eval"], where="run.json eval").to_dict(),
    }


def pool_runs(runs: Sequence[str | Path], out: str | Path, log=print) -> Path:
    """Pool the reproductions ``runs`` (disjoint training seeds, the same settings) into
    ``out`` and write its report; returns the path of ``report.md``."""
    runs = [Path(r) for r in runs]
    if len(runs) < 2:
        raise ConfigError("pooling needs at least two runs")
    out = Path(out)
    if any(out.resolve() == r.resolve() for r in runs):
        raise ConfigError(f"--out '{out}' is one of the pooled runs; choose another")
    infos = [_run_json(r) for r in runs]
    reference = _settings(infos[0])
    for run, info in zip(runs[1:], infos[1:], strict=True):
        differ = _differences(reference, _settings(info))
        if differ:
            raise ConfigError(
                f"'{run}' and '{runs[0]}' differ in {', '.join(differ)}: only runs of the "
                "same settings pool"
            )
    seen: dict[int, Path] = {}
    for run, info in zip(runs, infos, strict=True):
        for s in info["seeds"]:
            if s in seen:
                raise ConfigError(f"training seed {s} is in both '{seen[s]}' and '{run}'")
            seen[s] = run
    seeds = sorted(seen)
    out.mkdir(parents=True, exist_ok=True)
    for s in seeds:
        _copy_seed(seen[s] / f"seed{s}", out / f"seed{s}")
    episodes = [row for r in runs for row in read_rows(r / "results" / "episodes.csv")]
    write_rows(out / "results" / "episodes.csv", episodes)
    resummarize(out / "results")
    for name in reference["eval"]["campaigns"]:
        _pool_campaign(name, runs, out / "campaigns" / name)
    first = infos[0]
    pooled = {
        "preset": first["preset"],
        "seeds": seeds,
        "train": first["train"],
        "eval": first["eval"],
        "pooled_from": [
            {
                "run": str(r),
                "seeds": info["seeds"],
                **{k: info.get(k) for k in ("skyshield", "torch", "numpy", "machine")},
            }
            for r, info in zip(runs, infos, strict=True)
        ],
        **{k: _joined(infos, k) for k in ("skyshield", "python", "numpy", "torch")},
        "executor": _joined(infos, "executor"),
        "workers": _joined(infos, "workers"),
        "machine": _joined(infos, "machine"),
    }
    if any("shield" in i for i in infos):
        pooled["shield"] = first.get("shield")
    atomic_write_text(out / "run.json", json.dumps(pooled, indent=2) + "\n")
    # Each run's stage times (without its outputs' hashes, which name the run's own files).
    stages = {
        f"{stage} (seeds {', '.join(map(str, info['seeds']))})": {
            k: x for k, x in v.items() if k not in ("outputs", "jobs_s")
        }
        for info, r in zip(infos, runs, strict=True)
        for stage, v in _stages(r).items()
    }
    atomic_write_text(out / "stages.json", json.dumps(stages, indent=2) + "\n")
    from skyshield.evaluation.report import write_report

    log(f"pooled training seeds {seeds} from {len(runs)} runs into '{out}'")
    write_report(out, stages, weights=runs)
    return out / "report.md"


def _differences(a: dict[str, Any], b: dict[str, Any]) -> list[str]:
    out = []
    for part, x in a.items():
        y = b[part]
        if isinstance(x, dict):
            out += [f"{part}.{k}" for k in sorted(set(x) | set(y)) if x.get(k) != y.get(k)]
        elif x != y:
            out.append(part)
    return out


def regenerate_report(run: str | Path) -> Path:
    """Write ``run``'s summary (``results/summary.csv``) and report again from its episode
    rows with the current rules."""
    from skyshield.evaluation.report import write_report

    run = Path(run)
    _run_json(run)
    resummarize(run / "results")
    write_report(run, _stages(run))
    return run / "report.md"


def resummarize(folder: str | Path) -> Path:
    """``folder/summary.csv`` computed again from ``folder/episodes.csv`` (or ``.gz``)."""
    from skyshield.evaluation.report import parse_rows
    from skyshield.evaluation.stats import summarize, summary_fields

    folder = Path(folder)
    rows = parse_rows(read_rows(folder / "episodes.csv"))
    return atomic_write_csv(folder / "summary.csv", summarize(rows), summary_fields())


def _stages(run: Path) -> dict[str, Any]:
    path = run / "stages.json"
    if not path.is_file():
        return {}
    return {k: v for k, v in json.loads(path.read_text()).items() if isinstance(v, dict)}


def _joined(infos: Sequence[dict[str, Any]], key: str) -> str:
    values = list(dict.fromkeys(str(i.get(key)) for i in infos if i.get(key) is not None))
    return " + ".join(values)


def _copy_seed(source: Path, target: Path) -> None:
    if not (source / "ensemble" / "manifest.json").is_file():
        raise ConfigError(f"'{source}' has no ensemble/manifest.json")
    for pattern in SEED_FILES:
        for path in sorted(source.glob(pattern)):
            destination = target / path.relative_to(source)
            destination.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(path, destination)


def write_rows(path: Path, rows: list[dict[str, str]]) -> None:
    """CSV rows of possibly different columns, atomically: every column any row has, in
    first-seen order, empty where a row has none (read back as absent by ``parse_rows``)."""
    fields = list(dict.fromkeys(k for row in rows for k in row))
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=fields, restval="", lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    atomic_write_text(path, buffer.getvalue())


def _nan(value: Any) -> Any:
    """None (NaN in JSON) → NaN, recursively."""
    if value is None:
        return math.nan
    if isinstance(value, dict):
        return {k: _nan(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_nan(v) for v in value]
    return value


def _pool_campaign(name: str, runs: Sequence[Path], out: Path) -> None:
    from skyshield.evaluation.campaign import FLIGHT_FIELDS, _finite, seed_summary
    from skyshield.evaluation.figures import campaign_figures

    summaries, rows = [], []
    for r in runs:
        folder = r / "campaigns" / name
        if not (folder / "campaign.json").is_file():
            raise ConfigError(f"'{r}' has no campaign '{name}' (campaigns/{name}/campaign.json)")
        summaries.append(_nan(json.loads((folder / "campaign.json").read_text())))
        rows += read_rows(folder / "flights.csv")
    header_keys = ("campaign", "kind", "segments", "adaptive_signal", "flights", "replicas")
    header = {k: summaries[0][k] for k in header_keys}
    seeds = [s for summary in summaries for s in summary["training_seeds"]]
    per_seed = [p for summary in summaries for p in summary["per_seed"]]
    summary = seed_summary(header, per_seed, seeds)
    atomic_write_text(
        out / "campaign.json", json.dumps(_finite(summary), indent=2, allow_nan=False) + "\n"
    )
    atomic_write_csv(out / "flights.csv", rows, FLIGHT_FIELDS)
    campaign_figures(summary, out)
