"""`skyshield report`: pooling reproductions over disjoint training seeds, and writing a
committed run's report again with the current rules."""

import csv
import gzip
import json
import shutil

import numpy as np
import pytest

from skyshield.cli import main
from skyshield.errors import ConfigError
from skyshield.evaluation.pool import pool_runs, regenerate_report
from skyshield.evaluation.reproduce import reproduce
from skyshield.evaluation.stats import mean_interval, values_interval


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("pool")
    reproduce("smoke", root / "a", log=lambda _: None)
    reproduce("smoke", root / "b", first_seed=1, log=lambda _: None)
    return root


def _rows(path):
    with open(path, encoding="utf-8") as f:
        return list(csv.DictReader(f))


def test_first_seed_trains_and_names_the_given_seeds(two_runs):
    run = json.loads((two_runs / "b" / "run.json").read_text())
    assert run["seeds"] == [1]
    assert (two_runs / "b" / "seed1" / "ensemble" / "manifest.json").is_file()
    assert {r["training_seed"] for r in _rows(two_runs / "b" / "results" / "episodes.csv")} == {"1"}


def test_pooled_runs_stack_their_rows_and_judge_every_seed(two_runs, tmp_path, capsys):
    out = tmp_path / "pooled"
    assert main(["report", str(two_runs / "a"), str(two_runs / "b"), "--out", str(out)]) == 0
    assert "report:" in capsys.readouterr().out
    run = json.loads((out / "run.json").read_text())
    assert run["seeds"] == [0, 1]
    assert [p["seeds"] for p in run["pooled_from"]] == [[0], [1]]
    episodes = _rows(out / "results" / "episodes.csv")
    parts = [_rows(two_runs / r / "results" / "episodes.csv") for r in ("a", "b")]
    assert len(episodes) == sum(map(len, parts))
    summary = _rows(out / "results" / "summary.csv")
    assert {r["training_seeds"] for r in summary} == {"2"}
    # A cell's interval is now over both seeds (the seeds × episodes table of the two runs).
    clean = [r for r in episodes if r["method"] == "DDPG" and r["attack"] == "none"]
    table = np.array(
        [
            [
                float(r["total_reward"])
                for r in sorted(clean, key=lambda r: int(r["episode"]))
                if r["training_seed"] == s
            ]
            for s in ("0", "1")
        ]
    )
    (row,) = [r for r in summary if r["method"] == "DDPG" and r["attack"] == "none"]
    assert [
        float(row[k]) for k in ("total_reward_mean", "total_reward_low", "total_reward_high")
    ] == pytest.approx(list(mean_interval(table)))
    for name in run["eval"]["campaigns"]:
        pooled = json.loads((out / "campaigns" / name / "campaign.json").read_text())
        assert pooled["training_seeds"] == [0, 1] and len(pooled["per_seed"]) == 2
        diffs = [p["adaptive_reward"] - p["calibrated_reward"] for p in pooled["per_seed"]]
        interval = pooled["adaptive_minus_calibrated"]
        assert [interval[k] for k in ("mean", "low", "high")] == pytest.approx(
            list(values_interval(diffs))
        )
    report = (out / "report.md").read_text()
    # It opens with its verdicts, counted, and its figures say what they show.
    first = report.splitlines()[2]
    assert first.startswith("**Verdicts** on ") and " claim rows: **" in first
    assert "Fig 10: mean episode reward against the PGD budget ε, white-box attacker" in report
    assert "**Pooled from 2 runs**" in report and "training seeds [0, 1]" in report
    assert "each of the 2 training seeds" in report
    assert (out / "seed1" / "calibration" / "calibration.json").is_file()
    assert (out / "figures" / "trajectory_ddpg.png").is_file()  # flown from run a's weights


def test_pooling_refuses_what_does_not_stack(two_runs, tmp_path):
    with pytest.raises(ConfigError, match="training seed 0 is in both"):
        pool_runs([two_runs / "a", two_runs / "a"], tmp_path / "x")
    with pytest.raises(ConfigError, match="at least two runs"):
        pool_runs([two_runs / "a"], tmp_path / "x")
    other = tmp_path / "other"
    shutil.copytree(two_runs / "b", other)
    run = json.loads((other / "run.json").read_text())
    run["train"]["gamma"] = 0.9
    run["eval"]["episodes"] = 7
    (other / "run.json").write_text(json.dumps(run))
    with pytest.raises(ConfigError, match=r"differ in train\.gamma, eval\.episodes"):
        pool_runs([two_runs / "a", other], tmp_path / "x")
    with pytest.raises(ConfigError, match="is one of the pooled runs"):
        pool_runs([two_runs / "a", two_runs / "b"], two_runs / "b")
    with pytest.raises(ConfigError, match="not a reproduction"):
        pool_runs([two_runs / "a", tmp_path], tmp_path / "x")


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["report", "A", "B"], "pooling several runs needs --out DIR"),
        (["report", "A", "--out", "X"], "--out is for pooling several runs"),
        (["report", "nowhere"], "'nowhere' is not a reproduction (no run.json)"),
    ],
)
def test_bad_report_arguments_exit_2(argv, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("skyshield: error: ") and message in err and len(err.splitlines()) == 1


def test_a_committed_folder_gets_its_report_again_without_weights(two_runs, tmp_path):
    """A result folder keeps gzipped rows and no weights or training logs: the report is
    written again from the rows, and the figures it cannot draw are kept."""
    folder = tmp_path / "committed"
    shutil.copytree(two_runs / "a", folder)
    for path in folder.rglob("*.safetensors"):
        path.unlink()
    for path in (folder / "seed0" / "ensemble").glob("*/episodes.csv"):
        path.unlink()
    for name in ("results/episodes.csv", "campaigns/clean-pgd-clean/flights.csv"):
        path = folder / name
        with open(path, "rb") as f, gzip.open(path.with_name(path.name + ".gz"), "wb") as g:
            g.write(f.read())
        path.unlink()
    report = (folder / "report.md").read_text()
    trajectory = (folder / "figures" / "trajectory_ddpg.png").read_bytes()
    (folder / "report.md").write_text("stale")
    regenerate_report(folder)
    again = (folder / "report.md").read_text()
    assert "confirmed" in again or "not measurable" in again
    assert again.count("\n## ") == report.count("\n## ")
    assert "kept from the report that flew it" in again
    assert (folder / "figures" / "trajectory_ddpg.png").read_bytes() == trajectory


def test_a_pool_judged_on_some_of_its_seeds_is_that_run_again(two_runs, tmp_path):
    """``RunData.on_seeds``: the pool restricted to run a's seed has run a's summary and
    campaigns (the statistics recomputed over the seeds kept)."""
    from skyshield.evaluation.report import load_run

    out = tmp_path / "pooled"
    pool_runs([two_runs / "a", two_runs / "b"], out)
    pooled, alone = load_run(out), load_run(two_runs / "a")
    subset = pooled.on_seeds([0])
    assert subset.seeds == [0] and len(subset.episodes) == len(alone.episodes)

    def cells(rows):
        return {
            (r["method"], r["attack"], r["eps"], r["threat_model"]): round(
                r["total_reward_high"], 9
            )
            for r in rows
        }

    assert cells(subset.summary) == cells(alone.summary)
    for (mine, _), (theirs, _) in zip(subset.campaigns, alone.campaigns, strict=True):
        assert mine["adaptive_reward"] == pytest.approx(theirs["adaptive_reward"])
        assert mine["training_seeds"] == theirs["training_seeds"] == [0]
    assert [c.verdict for c in subset.claims()] == [c.verdict for c in alone.claims()]


def test_a_missing_rows_file_names_both_forms(tmp_path):
    from skyshield.io import read_csv_rows

    with pytest.raises(
        ConfigError, match=r"episodes\.csv' does not exist \(nor 'episodes\.csv\.gz'\)"
    ):
        read_csv_rows(tmp_path / "episodes.csv")
