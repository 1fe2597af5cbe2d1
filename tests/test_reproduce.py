"""`skyshield reproduce` on the smoke preset: files, tables, report, resume, executors."""

import csv
import json
import sys

import numpy as np
import pytest

from skyshield.cli import main
from skyshield.evaluation.harness import ROW_FIELDS
from skyshield.evaluation.reproduce import reproduce
from skyshield.evaluation.stats import mean_interval, summarize


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce") / "smoke"
    logs = []
    report = reproduce("smoke", out, log=logs.append)
    return out, report, logs


def _rows(path):
    with open(path, encoding="utf-8") as f:
        return list(csv.DictReader(f))


def test_smoke_writes_every_output_with_the_right_tables(smoke):
    out, report, logs = smoke
    # smoke trains too briefly for any member to pass the ΔH rule: all are used, with a warning
    warnings = [line for line in logs if line.startswith("warning:")]
    assert all("passed the ΔH rule" in w and "using all 2 trained members" in w for w in warnings)
    assert [line for line in logs if line not in warnings] == [
        "stage train: ensemble and baselines for seeds 0",
        "stage calibrate",
        "stage evaluate: 3 episodes per cell, threat models grey-box, white-box",
        "stage campaign: attack campaigns clean-pgd-clean",
        "stage report",
    ]
    stages = json.loads((out / "stages.json").read_text())
    assert list(stages) == ["train", "calibrate", "evaluate", "campaign", "report"]
    done_at = [stages[k]["ended_at_s"] for k in stages]
    assert done_at == sorted(done_at) and all(v["wall_s"] <= done_at[-1] for v in stages.values())
    assert set(stages["train"]["jobs_s"]) == {"ensemble/0", "baselines/0"}  # each job's time
    assert len(stages["evaluate"]["jobs_s"]) == 6 and "jobs_s" not in stages["report"]
    for name in (
        "run.json",
        "stages.json",
        "results/episodes.csv",
        "results/summary.csv",
        "report.md",
        "report.html",
        "seed0/ensemble/manifest.json",
        "seed0/baselines/pr-mdp/agent.json",
        "seed0/calibration/calibration.json",
        "figures/fig5_learning_curves.png",
        "figures/fig6_delta_h.png",
        "figures/fig9_sampler_ablation.png",
        "figures/fig10_reward_pgd_grey-box.png",
        "figures/fig10_reward_pgd_white-box.png",
        "figures/fig11_conflicts_pgd_white-box.png",
        "figures/fig12_conflict_free_pgd_grey-box.png",
        "figures/fig13_reward_gnss.png",
        "figures/trajectory_ddpg.png",
        "figures/trajectory_meta-dts-calibrated.png",
        "campaigns/clean-pgd-clean/campaign.json",
        "campaigns/clean-pgd-clean/flights.csv",
        "campaigns/clean-pgd-clean/regret.png",
    ):
        assert (out / name).is_file(), name
    episodes = _rows(out / "results" / "episodes.csv")
    assert list(episodes[0]) == list(ROW_FIELDS)
    methods = {r["method"] for r in episodes}
    cells = {(r["attack"], r["eps"], r["threat_model"]) for r in episodes}
    assert cells == {
        ("none", "0.0", "none"),
        ("pgd", "2.0", "grey-box"),
        ("pgd", "2.0", "white-box"),
        ("gnss-constant", "0.0", "sensor"),
        ("gnss-drift", "0.0", "sensor"),
        ("gnss-zone", "0.0", "sensor"),
    }
    # DDPG, 2 AR members, 3 baselines, the planner, 2 samplers × 2 modes, best in hindsight
    assert len(methods) == 12 and "best member (hindsight)" in methods
    assert len(episodes) == 12 * 6 * 3
    for method in methods:  # every method saw the same episodes
        seeds = sorted(
            int(r["seed"]) for r in episodes if r["method"] == method and r["attack"] == "none"
        )
        assert seeds == [1_000_000, 1_000_001, 1_000_002]
    summary = _rows(out / "results" / "summary.csv")
    assert len(summary) == 12 * 6
    assert {
        "total_reward_mean",
        "total_reward_low",
        "conflict_free_high",
        "threat_model",
        "total_reward_vs_clean_low",
        "conflict_free_vs_clean_high",
    } <= set(summary[0])
    # DDPG is its own grey-box surrogate: both threat models fly the same episodes.
    ddpg = {
        r["threat_model"]: r["total_reward_mean"]
        for r in summary
        if r["method"] == "DDPG" and r["attack"] == "pgd"
    }
    assert ddpg["grey-box"] == ddpg["white-box"]
    text = report.read_text()
    for claim in (
        "ΔH falls with α",
        "grows ~linearly in ε",
        "least-shifted member changes",
        "gains ~50% reward over DDPG",
        "gains ~50% reward over AdvDDPG",
        "more conflict-free episodes than AdvDDPG",
        "than PR-MDP",
        "safest sampler",
        "best method under GNSS spoofing (gnss-zone)",
        "## Attack cells",
        "## Attack campaigns (claim C7)",
        "C7 clean-pgd-clean: adaptive ≥ the best fixed member",
        "C7 clean-pgd-clean: adaptive > the calibrated DTS mixture",
        "grey-box",
        "white-box",
        "cannot be won",
    ):
        assert claim in text, claim
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") >= 8 and "</html>" in html
    # Without --shield: no shielded rows, no shield section, no shield figure.
    assert not any(m.endswith(" + shield") for m in methods)
    assert "## Run-time assurance shield" not in text
    assert not (out / "figures" / "shield_trajectory.png").exists()


def test_rerun_skips_finished_stages_and_redoes_a_corrupted_one(smoke):
    out, _, _ = smoke
    logs = []
    reproduce("smoke", out, log=logs.append)
    assert all("skipped" in line for line in logs), logs
    before = _rows(out / "results" / "summary.csv")
    (out / "results" / "summary.csv").write_text("truncated")
    logs = []
    reproduce("smoke", out, log=logs.append)
    # The evaluation runs again, and the report that reads it; not the campaigns.
    assert logs[:4] == [
        "stage train: done (skipped)",
        "stage calibrate: done (skipped)",
        "stage campaign: done (skipped)",
        "stage report: runs again (evaluate run again)",
    ]
    assert logs[4].startswith("stage evaluate: ") and logs[5] == "stage report"
    assert _rows(out / "results" / "summary.csv") == before  # same seeds, same numbers
    with pytest.raises(Exception, match="other training settings"):
        reproduce("smoke", out, train_overrides=["episodes=7"])
    (out / "seed0" / "ensemble" / "manifest.json").unlink()  # invalidates the train stage
    logs = []
    reproduce("smoke", out, log=logs.append)  # training resumes from its final checkpoints
    assert logs[:4] == [
        "stage calibrate: runs again (train run again)",
        "stage evaluate: runs again (train, calibrate run again)",
        "stage campaign: runs again (calibrate run again)",
        "stage report: runs again (train, calibrate, evaluate, campaign run again)",
    ]
    assert logs[4].startswith("stage train: ensemble")
    assert len([line for line in logs if not line.startswith("warning:")]) == 9
    assert _rows(out / "results" / "summary.csv") == before


def test_a_moved_run_directory_resumes_from_any_working_directory(smoke, tmp_path, monkeypatch):
    import shutil

    moved = tmp_path / "elsewhere" / "run"
    shutil.copytree(smoke[0], moved)
    monkeypatch.chdir(tmp_path / "elsewhere")
    logs = []
    reproduce("smoke", "run", log=logs.append)
    assert all("skipped" in line for line in logs), logs
    stages = json.loads((moved / "stages.json").read_text())
    recorded = [p for stage in stages.values() for p in stage["outputs"]]
    assert "results/summary.csv" in recorded and not any(p.startswith("/") for p in recorded)
    # A record of before, relative to the working directory it was written from, still counts.
    for stage in stages.values():
        stage["outputs"] = {f"run/{p}": h for p, h in stage["outputs"].items()}
    (moved / "stages.json").write_text(json.dumps(stages))
    logs = []
    reproduce("smoke", "run", log=logs.append)
    assert all("skipped" in line for line in logs), logs


def test_changed_evaluation_settings_keep_the_trained_agents(smoke, tmp_path):
    import shutil

    out = tmp_path / "copy"
    shutil.copytree(smoke[0], out)
    logs = []
    reproduce(
        "smoke", out, eval_overrides=["threat_models=['white-box']", "gnss=false"], log=logs.append
    )
    # Evaluation settings alone: the evaluation and the report run again, not the
    # calibration nor the campaigns, which do not read them.
    assert logs[:5] == [
        "stage train: done (skipped)",
        "stage calibrate: done (skipped)",
        "stage evaluate: runs again (eval.gnss, eval.threat_models changed)",
        "stage campaign: done (skipped)",
        "stage report: runs again (evaluate run again)",
    ]
    assert "stage evaluate: 3 episodes per cell, threat models white-box" in logs
    cells = {(r["attack"], r["threat_model"]) for r in _rows(out / "results" / "episodes.csv")}
    assert cells == {("none", "none"), ("pgd", "white-box")}
    # A campaign setting alone: the campaigns and the report run again, nothing else.
    logs = []
    reproduce(
        "smoke",
        out,
        eval_overrides=["threat_models=['white-box']", "gnss=false", "campaign_replicas=2"],
        log=logs.append,
    )
    assert logs[:5] == [
        "stage train: done (skipped)",
        "stage calibrate: done (skipped)",
        "stage evaluate: done (skipped)",
        "stage campaign: runs again (eval.campaign_replicas changed)",
        "stage report: runs again (campaign run again)",
    ]
    assert (
        json.loads((out / "campaigns/clean-pgd-clean/campaign.json").read_text())["replicas"] == 2
    )


def test_settings_that_drop_the_campaigns_and_the_condition_tables_leave_none_behind(
    smoke, tmp_path
):
    import shutil

    out = tmp_path / "copy"
    shutil.copytree(smoke[0], out)
    assert (out / "seed0/calibration/conditions.json").is_file()
    assert "C7 clean-pgd-clean" in (out / "report.md").read_text()
    reproduce("smoke", out, eval_overrides=["campaigns=[]", "condition_episodes=0"])
    # The earlier campaign folder stays on disk but is not judged; the old table is gone.
    assert (out / "campaigns/clean-pgd-clean/campaign.json").is_file()
    assert "C7 clean-pgd-clean" not in (out / "report.md").read_text()
    assert not (out / "seed0/calibration/conditions.json").exists()


def test_mean_interval_covers_a_known_mean():
    rng = np.random.default_rng(0)
    x = rng.normal(3.0, 2.0, size=400)
    mean, low, high = mean_interval(x)
    assert low < 3.0 < high and mean == pytest.approx(x.mean())
    assert high - low == pytest.approx(2 * 1.96 * 2.0 / 20, rel=0.2)  # ≈ ±1.96 σ/√n
    assert mean_interval([1.0, 1.0, 1.0]) == (1.0, 1.0, 1.0)
    rates = summarize(
        [
            {
                "method": "m",
                "attack": "none",
                "eps": 0.0,
                "training_seed": 0,
                "episode": k,
                "conflict_free": k < 9,
            }
            for k in range(10)
        ],
        metrics=("conflict_free",),
    )
    assert rates[0]["conflict_free_mean"] == pytest.approx(0.9)
    assert rates[0]["conflict_free_low"] < 0.9 <= rates[0]["conflict_free_high"]


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["reproduce", "--preset", "huge"], "unknown preset 'huge'"),
        (["reproduce", "--seeds", "0"], "--seeds: expected a positive integer"),
        (["reproduce", "--executor", "slurm"], "invalid choice: 'slurm'"),
        (["reproduce", "--workers", "0"], "--workers: expected a positive integer"),
        (["reproduce", "--first-seed", "-1"], "--first-seed: expected a non-negative integer"),
        (
            ["reproduce", "--preset", "smoke", "--eval-set", "samplers=['oracle']"],
            "unknown sampler 'oracle'",
        ),
        (["reproduce", "--preset", "smoke", "--eval-set", "episodes=0"], "episodes must be ≥ 1"),
        (["reproduce", "--preset", "smoke", "--eval-set", "colour=red"], "unknown key 'colour'"),
        (["reproduce", "--preset", "smoke", "--set", "gamma=7"], "gamma must lie in (0, 1)"),
    ],
)
def test_bad_reproduce_arguments_exit_2(argv, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main([*argv, "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("skyshield: error: ") and message in err and len(err.splitlines()) == 1


def test_run_json_records_versions_and_seeds(smoke):
    run = json.loads((smoke[0] / "run.json").read_text())
    assert run["seeds"] == [0] and run["preset"] == "smoke"
    assert {"skyshield", "python", "numpy", "torch", "train", "eval"} <= set(run)


def test_evaluate_command_on_a_trained_ensemble(smoke, tmp_path, capsys):
    root = smoke[0] / "seed0"
    out = tmp_path / "eval"
    assert (
        main(
            [
                "evaluate",
                "--ensemble",
                str(root / "ensemble"),
                "--baselines",
                str(root / "baselines"),
                "--calibration",
                str(root / "calibration"),
                "--attack",
                "none",
                "--attack",
                "fgsm",
                "--eps",
                "1",
                "--episodes",
                "2",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    episodes = _rows(out / "results" / "episodes.csv")
    assert {(r["attack"], r["threat_model"]) for r in episodes} == {
        ("none", "none"),
        ("fgsm", "grey-box"),
        ("fgsm", "white-box"),
    }
    assert len({r["method"] for r in episodes}) == 12 and len(episodes) == 12 * 3 * 2
    captured = capsys.readouterr()
    assert "11 methods × 2 attack cells × 2 episodes" in captured.out
    table = [line for line in captured.out.splitlines() if line.startswith("DDPG ")]
    assert len(table) == 3 and "fgsm ε 1 white-box" in "".join(table)  # the summary, printed
    assert all("%" in line and "[" in line for line in table)
    assert "passed the ΔH rule" in captured.err  # all members used, with the warning
    assert (
        main(
            [
                "evaluate",
                "--ensemble",
                str(root / "ensemble"),
                "--attack",
                "laser",
                "--out",
                str(out),
            ]
        )
        == 2
    )
    assert "unknown attack 'laser'" in capsys.readouterr().err


def test_executor_errors_and_the_local_process_pool():
    import operator

    from skyshield.errors import ConfigError
    from skyshield.parallel import make_executor

    pool = make_executor("local", 2)
    try:
        assert pool.map([(operator.add, (1, 2)), (pow, (2, 5))]) == [3, 32]
    finally:
        pool.close()
    with pytest.raises(ConfigError, match="unknown executor"):
        make_executor("slurm")
    with pytest.raises(ConfigError, match="workers"):
        make_executor("local", 0)


_ORPHAN_PARENT = """
import os, sys, time
from skyshield.parallel import make_executor

pool = make_executor("local", 2)
handle = pool.submit(os.getpid, ())
print(pool.result(handle), flush=True)  # a worker's pid
pool.submit(time.sleep, (300,))
time.sleep(300)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_a_killed_parent_leaves_no_pool_worker_behind(tmp_path):
    import os
    import signal
    import subprocess
    import time

    parent = subprocess.Popen(
        [sys.executable, "-c", _ORPHAN_PARENT], stdout=subprocess.PIPE, text=True
    )
    try:
        worker = int(parent.stdout.readline())
        assert os.path.exists(f"/proc/{worker}")
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait(timeout=30)
        deadline = time.monotonic() + 30
        while os.path.exists(f"/proc/{worker}") and time.monotonic() < deadline:
            time.sleep(0.2)
        gone = not os.path.exists(f"/proc/{worker}")
        if not gone:
            os.kill(worker, signal.SIGKILL)
        assert gone, "the pool worker outlived its killed parent"
    finally:
        if parent.poll() is None:
            parent.kill()


def _slow_square(x, seconds):
    import time

    time.sleep(seconds)
    return x * x


def _fail(message):
    raise RuntimeError(message)


@pytest.mark.parametrize("workers", [1, 2])
def test_run_tasks_starts_each_task_after_its_inputs_most_urgent_first(workers):
    from skyshield.parallel import Task, make_executor, run_tasks

    # "long" holds its worker long enough that the other worker, however slowly its process
    # starts on a loaded machine, runs the other tasks meanwhile (0.3 s was not: a
    # spawned worker can take longer than that to import the package).
    tasks = [
        Task("late", _slow_square, (2, 0.0), priority=5),
        Task("long", _slow_square, (3, 3.0), priority=0),
        Task("after-long", _slow_square, (4, 0.0), after=("long",), priority=0),
        Task("after-skipped", _slow_square, (5, 0.0), after=("not in the graph",), priority=1),
    ]
    started, done = [], []
    pool = make_executor("local", workers)
    try:
        results = run_tasks(
            pool, tasks, on_done=lambda k, r: done.append(k), on_start=started.append
        )
    finally:
        pool.close()
    assert results == {"late": 4, "long": 9, "after-long": 16, "after-skipped": 25}
    assert started.index("after-long") > done.index("long")  # waited for its input
    if workers == 1:  # one at a time: by priority among the ready tasks
        assert started == ["long", "after-long", "after-skipped", "late"]
    else:  # "late" (priority 5) ran while "long" held the other worker
        assert started[:2] == ["long", "after-skipped"]
        assert done.index("late") < done.index("long")


def test_run_tasks_errors():
    from skyshield.parallel import Task, make_executor, run_tasks

    pool = make_executor("local", 1)
    try:
        with pytest.raises(ValueError, match="wait on each other"):
            run_tasks(
                pool, [Task("a", abs, (1,), after=("b",)), Task("b", abs, (1,), after=("a",))]
            )
        with pytest.raises(ValueError, match="unique"):
            run_tasks(pool, [Task("a", abs, (1,)), Task("a", abs, (2,))])
        done = []
        with pytest.raises(RuntimeError, match="broken"):
            run_tasks(
                pool,
                [Task("bad", _fail, ("broken",)), Task("next", abs, (-1,), after=("bad",))],
                on_done=lambda k, r: done.append(k),
            )
        assert done == []  # nothing after a failure
    finally:
        pool.close()


def test_evaluate_command_bad_inputs(smoke, tmp_path, capsys):
    root = smoke[0] / "seed0"
    base = ["evaluate", "--ensemble", str(root / "ensemble"), "--out", str(tmp_path / "e")]
    for extra, message in (
        (["--eps", "0"], "--eps: budgets must be > 0"),
        (["--baselines", str(tmp_path / "none")], "is not a directory"),
        (["--calibration", str(tmp_path)], "no calibration.json"),
    ):
        assert main([*base, *extra]) == 2
        assert message in capsys.readouterr().err
