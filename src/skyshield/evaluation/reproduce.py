"""``skyshield reproduce``: train, calibrate, evaluate and report, resumably, in stages.

::

    OUT/
      run.json                      preset, resolved configs, seeds, versions
      stages.json                   finished stages, their outputs' SHA-256 and wall times
      seed0/ensemble/ …             DDPG + AR-DDPG members (skyshield ensemble)
      seed0/baselines/pr-mdp/ …     the baselines
      seed0/calibration/            calibration.json, Fig 7, Fig 8, regret
      results/episodes.csv          one row per method × attack × ε × threat model × seed ×
                                    episode
      results/summary.csv           means, 95% hierarchical-bootstrap intervals and effects
                                    against clean per cell
      figures/                      Figs 5, 6, 9–13 and trajectories
      report.md, report.html

A stage is skipped when ``stages.json`` says it finished and every output it recorded still
has the recorded hash; otherwise it (and every later stage) runs again. Changed evaluation
settings (``--eval-set``, or a new release's evaluation preset) keep the trained agents and
run calibrate, evaluate and report again; changed training settings need another ``--out``.
Independent jobs (training per seed, evaluation per seed, cell and threat model) go through
an executor (:mod:`skyshield.parallel`).
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from skyshield.config import PRESETS, TrainConfig, apply_overrides
from skyshield.errors import ConfigError
from skyshield.evaluation.config import EVAL_PRESETS, EvalConfig
from skyshield.io import atomic_write_text


# ------------------------------------------------------------------------ jobs
def _threads(n: int) -> None:
    """Every job fixes its torch thread count, so results do not depend on the executor."""
    import torch

    torch.set_num_threads(n)


def train_job(
    kind: str, config: dict, eval_config: dict, seed: int, out: str, threads: int = 1
) -> list[str]:
    """Train the ensemble (``kind = "ensemble"``) or the baselines of one seed."""
    _threads(threads)
    from skyshield.agents.algorithms import make_spec
    from skyshield.agents.ensemble import build_ensemble
    from skyshield.agents.trainer import train

    train_config = TrainConfig.from_dict(config)
    root = Path(out) / f"seed{seed}"
    target = root / ("ensemble" if kind == "ensemble" else "baselines")
    # An interrupted (or invalidated) stage continues from the trainer's checkpoints.
    resume = any(target.glob("*/checkpoint/state.json"))
    if kind == "ensemble":
        build_ensemble(train_config, [seed], target, resume=resume)
        return [str(target / "manifest.json")]
    names = EvalConfig.from_dict(eval_config).baselines
    specs = [make_spec(name, seed) for name in names]
    dirs = [target / name for name in names]
    train(specs, train_config, dirs, resume=resume)
    return [str(d / "agent.json") for d in dirs]


def calibrate_job(eval_config: dict, seed: int, out: str, threads: int = 1) -> list[str]:
    """Calibrate one seed's ensemble; writes calibration.json and its figures."""
    _threads(threads)
    from skyshield.agents.ensemble import load_kept_members
    from skyshield.meta.calibration import calibrate, collect_states, write_calibration

    ev = EvalConfig.from_dict(eval_config)
    root = Path(out) / f"seed{seed}"
    reference, members, _ = load_kept_members(root / "ensemble")
    states = collect_states(reference, reference.config.scenario, ev.calibration_states, seed=seed)
    result = calibrate(
        reference,
        members,
        states,
        steps_per_segment=ev.steps_per_segment,
        samplers=ev.samplers,
        discount=ev.discount,
        fw_steps=ev.fw_steps,
        seed=seed,
    )
    written = write_calibration(result, root / "calibration")
    from skyshield.meta.conditions import CONDITIONS_FILE, DETECTOR_WINDOW, calibrate_conditions

    if not ev.condition_episodes:  # a table of earlier settings is not this calibration's
        (root / "calibration" / CONDITIONS_FILE).unlink(missing_ok=True)
    else:
        table = calibrate_conditions(
            reference,
            members,
            ev.scenario,
            ev.eps,
            episodes=ev.condition_episodes,
            pgd_steps=ev.pgd_steps,
            window=max(3, min(DETECTOR_WINDOW, ev.window)),
            switch_every=ev.switch_every,
            seed=seed,
        )
        written.append(table.save(root / "calibration"))
    return [str(p) for p in written]


def attack_cells(ev: EvalConfig):
    """The evaluated attack cells: none, PGD at each ε, the GNSS spoofing cells."""
    from skyshield.evaluation.harness import standard_attacks

    return standard_attacks(ev.eps, ev.gnss, ev.pgd_steps)


def evaluation_jobs(ev: EvalConfig) -> list[tuple[int, str]]:
    """``(cell, threat model)`` pairs of one seed's evaluation, one job each."""
    from skyshield.evaluation.harness import cell_threat_models

    return [
        (cell, tm)
        for cell, spec in enumerate(attack_cells(ev))
        for tm in cell_threat_models(spec, ev.threat_models)
    ]


def evaluate_job(
    eval_config: dict,
    seed: int,
    out: str,
    threads: int = 1,
    cell: int = 0,
    threat_model: str | None = None,
) -> list[dict[str, Any]]:
    """Every method of one training seed under attack cell ``cell`` of :func:`attack_cells`
    (one threat model of it, or all of ``threat_models``)."""
    _threads(threads)
    from skyshield.agents.ensemble import load_kept_members
    from skyshield.evaluation.harness import evaluate
    from skyshield.evaluation.methods import build_methods, load_baselines

    ev: EvalConfig = EvalConfig.from_dict(eval_config)
    root = Path(out) / f"seed{seed}"
    reference, members, _ = load_kept_members(root / "ensemble")
    calibration = json.loads((root / "calibration" / "calibration.json").read_text())
    baselines = load_baselines(root / "baselines", ev.baselines)
    methods = build_methods(reference, members, baselines, calibration["posteriors"], ev, seed)
    spec = attack_cells(ev)[cell]
    seeds = [ev.episode_seed + k for k in range(ev.episodes)]
    threat_models = (threat_model,) if threat_model in ev.threat_models else ev.threat_models
    return evaluate(
        methods,
        [spec],
        seeds,
        scenario=ev.scenario,
        surrogate=reference,
        threat_models=threat_models,
        training_seed=seed,
        attack_seed=seed * 1000 + cell,
        shield=_shield(ev),
    )


def _shield(ev: EvalConfig):
    if not ev.shield:
        return None
    from skyshield.safety import ShieldConfig

    return ShieldConfig()


def campaign_job(eval_config: dict, seed: int, out: str, threads: int = 1, name: str = "") -> Any:
    """One training seed through the built-in campaign ``name`` (a CampaignRun)."""
    _threads(threads)
    from skyshield.agents.ensemble import load_kept_members
    from skyshield.evaluation.campaign import load_campaign, run_campaign, with_overrides
    from skyshield.meta.conditions import CONDITIONS_FILE, ConditionTable

    ev = EvalConfig.from_dict(eval_config)
    root = Path(out) / f"seed{seed}"
    reference, members, _ = load_kept_members(root / "ensemble")
    calibration = json.loads((root / "calibration" / "calibration.json").read_text())
    campaign = with_overrides(load_campaign(name), ev.campaign_replicas, ev.pgd_steps)
    # With condition_episodes = 0 the adaptive meta-policy learns from onboard feedback alone,
    # whatever table an earlier run left.
    conditions = None
    if ev.condition_episodes and (root / "calibration" / CONDITIONS_FILE).is_file():
        conditions = ConditionTable.load(root / "calibration")
    return run_campaign(
        campaign,
        reference,
        members,
        calibration["posteriors"].get("dts"),
        sampler=ev.campaign_sampler,
        switch_every=ev.switch_every,
        seed=seed,
        adaptive_options={"conditions": conditions, "window": ev.window},
    )


#: Evaluation jobs by expected cost, most expensive first (the threat model decides: a
#: white-box attack differentiates through every method's own networks).
JOB_COST_RANK = {"white-box": 0, "campaign": 1, "grey-box": 2, "sensor": 3, "none": 4}


def _keys(tasks: Sequence[Any]) -> list[Any]:
    return [t.key for t in tasks]


# -------------------------------------------------------------------- pipeline
def _sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


class _Stages:
    """``stages.json``: each finished stage's outputs (paths relative to the run directory,
    so that it resumes from any working directory or after a move) and their SHA-256."""

    def __init__(self, out: Path) -> None:
        self.out = out
        self.path = out / "stages.json"
        self.data: dict[str, Any] = {}
        if self.path.is_file():
            try:
                self.data = json.loads(self.path.read_text())
            except (UnicodeDecodeError, json.JSONDecodeError):
                self.data = {}

    def valid(self, stage: str) -> bool:
        """Whether ``stage`` is recorded as done and its outputs are as it wrote them."""
        entry = self.data.get(stage)
        return bool(
            isinstance(entry, dict)
            and entry.get("done")
            and all(
                self._file(p).is_file() and _sha256(self._file(p)) == h
                for p, h in entry.get("outputs", {}).items()
            )
        )

    def _record(self, path: str | Path) -> str:
        """An output as ``stages.json`` records it: relative to the run directory."""
        return Path(os.path.relpath(Path(path).resolve(), self.out.resolve())).as_posix()

    def _file(self, recorded: str) -> Path:
        """A recorded output: relative to the run directory (a record written before the
        paths were, relative to the working directory, is still found from there)."""
        path = self.out / recorded
        return path if path.is_file() or not Path(recorded).is_file() else Path(recorded)

    def forget(self, *names: str) -> None:
        for name in names:
            self.data.pop(name, None)
        atomic_write_text(self.path, json.dumps(self.data, indent=2) + "\n")

    def finish(
        self,
        stage: str,
        outputs: Sequence[str],
        wall_s: float,
        ended_at_s: float | None = None,
        jobs_s: dict[str, float] | None = None,
    ) -> None:
        """Record a finished stage: ``wall_s`` from its first job's start to its end,
        ``ended_at_s`` from the start of this run of the pipeline (the stages overlap), and
        each job's own wall time (``jobs_s``, for planning: ``benchmarks/paper_protocol.py``)."""
        self.data[stage] = {
            "done": True,
            "wall_s": round(wall_s, 2),
            **({} if ended_at_s is None else {"ended_at_s": round(ended_at_s, 2)}),
            **({"jobs_s": jobs_s} if jobs_s else {}),
            "outputs": {self._record(p): _sha256(Path(p)) for p in outputs},
        }
        atomic_write_text(self.path, json.dumps(self.data, indent=2) + "\n")


def reproduce(
    preset: str,
    out: str | Path,
    *,
    seeds: int = 1,
    first_seed: int = 0,
    executor: str = "local",
    workers: int = 1,
    train_overrides: Sequence[str] = (),
    eval_overrides: Sequence[str] = (),
    log: Callable[[str], None] = print,
    progress: bool = False,
) -> Path:
    """Run (or resume) the whole pipeline over training seeds ``first_seed`` …
    ``first_seed + seeds − 1``; returns the path of ``report.md``. ``progress``: a progress
    bar over the jobs (the log lines are written above it)."""
    from skyshield._version import __version__
    from skyshield.config import resolve_config
    from skyshield.envs.scenarios import get_scenario
    from skyshield.parallel import Task, make_executor, run_tasks

    if preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r} (choose from {', '.join(PRESETS)})")
    if seeds < 1:
        raise ConfigError(f"seeds must be ≥ 1, got {seeds}")
    if first_seed < 0:
        raise ConfigError(f"first_seed must be ≥ 0, got {first_seed}")
    seed_list = list(range(first_seed, first_seed + seeds))
    config = resolve_config(preset, None, train_overrides)
    ev = apply_overrides(EVAL_PRESETS[preset], eval_overrides)
    get_scenario(config.scenario)  # both scenarios fail here, before anything is written
    get_scenario(ev.scenario)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    run = {
        "preset": preset,
        "seeds": seed_list,
        "train": config.to_dict(),
        "eval": ev.to_dict(),
        "skyshield": __version__,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "torch": _torch_version(),
        "executor": executor,
        "workers": workers,
        "machine": _machine(),
    }
    if ev.shield:
        import dataclasses

        run["shield"] = dataclasses.asdict(_shield(ev))  # the settings the report names
    previous = out / "run.json"
    stages = _Stages(out)
    old = json.loads(previous.read_text()) if previous.is_file() else None
    if old is not None and stage_settings(old, STAGES[0]) != stage_settings(run, STAGES[0]):
        raise ConfigError(
            f"'{out}' holds a reproduction with other training settings; choose another --out"
        )
    to_run = stages_to_run(stages, old, run, log)
    # Forgotten before run.json changes: an interrupted run resumes with them still to run.
    stages.forget(*to_run)
    atomic_write_text(out / "run.json", json.dumps(run, indent=2) + "\n")
    pool = make_executor(executor, workers)
    train_dict, eval_dict, out_dir = config.to_dict(), ev.to_dict(), str(out)
    import os

    threads = max(1, (os.cpu_count() or 1) // workers)
    jobs_per_seed = evaluation_jobs(ev)
    cells = [(s, c, tm) for s in seed_list for c, tm in jobs_per_seed]
    campaign_runs = [(name, s) for name in ev.campaigns for s in seed_list]

    # Every job of every stage in one graph: a job starts as soon as the jobs it reads from
    # are done (a seed's calibration after its ensemble, its evaluation after its
    # calibration and baselines, …), so the stages overlap and no worker waits for the
    # slowest job of a stage. Ready jobs start by priority: training first (the ensembles,
    # which take about twice their seed's baselines, before the baselines), then each
    # calibration (short, and it unblocks a seed), then the longest jobs (JOB_COST_RANK).
    graph: dict[str, list[Task]] = {
        "train": [
            Task(
                ("train", kind, s),
                train_job,
                (kind, train_dict, eval_dict, s, out_dir, threads),
                priority=(0, rank, s),
            )
            for rank, kind in enumerate(("ensemble", "baselines"))
            for s in seed_list
        ],
        "calibrate": [
            Task(
                ("calibrate", s),
                calibrate_job,
                (eval_dict, s, out_dir, threads),
                after=(("train", "ensemble", s),),
                priority=(1, 0, s),
            )
            for s in seed_list
        ],
        "evaluate": [
            Task(
                ("evaluate", s, c, tm),
                evaluate_job,
                (eval_dict, s, out_dir, threads, c, tm),
                after=(("calibrate", s), ("train", "baselines", s)),
                priority=(2, JOB_COST_RANK.get(tm, len(JOB_COST_RANK)), s),
            )
            for s, c, tm in cells
        ],
        "campaign": [
            Task(
                ("campaign", name, s),
                campaign_job,
                (eval_dict, s, out_dir, threads, name),
                after=(("calibrate", s),),
                priority=(2, JOB_COST_RANK["campaign"], s),
            )
            for name, s in campaign_runs
        ],
    }

    def train_outputs(results):
        return [p for key in _keys(graph["train"]) for p in results[key]]

    def calibrate_outputs(results):
        from skyshield.agents.ensemble import load_kept_members

        for s in seed_list:
            warning = load_kept_members(out / f"seed{s}" / "ensemble")[2]
            if warning:
                log(warning)
        return [p for key in _keys(graph["calibrate"]) for p in results[key]]

    def evaluate_outputs(results):
        from skyshield.evaluation.harness import write_results

        rows = [row for s, c, tm in cells for row in results[("evaluate", s, c, tm)]]
        return write_results(rows, out)

    def campaign_outputs(results):
        from skyshield.evaluation.campaign import write_campaign

        paths = []
        for name in ev.campaigns:
            runs = [results[("campaign", name, s)] for s in seed_list]
            paths += write_campaign(out / "campaigns" / name, runs, seed_list)
        return [str(p) for p in paths]

    def report_outputs(_results):
        from skyshield.evaluation.report import write_report

        return write_report(out, stages.data)

    plan = (
        (
            "train",
            "ensemble and baselines for seeds " + ", ".join(map(str, seed_list)),
            train_outputs,
        ),
        ("calibrate", "", calibrate_outputs),
        (
            "evaluate",
            f"{ev.episodes} episodes per cell, threat models {', '.join(ev.threat_models)}",
            evaluate_outputs,
        ),
        (
            "campaign",
            f"attack campaigns {', '.join(ev.campaigns) or '(none)'}",
            campaign_outputs,
        ),
        ("report", "", report_outputs),
    )
    clock = time.perf_counter()
    tasks = [task for name in to_run for task in graph.get(name, [])]
    bar = None
    if progress and tasks:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(tasks), unit="job", desc="reproduce", disable=None)
        log = bar.write
    stage_of = {task.key: name for name in graph for task in graph[name]}
    remaining = {name: len(graph.get(name, [])) for name in to_run}
    started: dict[str, float] = {}
    results: dict[Any, Any] = {}
    job_started: dict[Any, float] = {}
    job_seconds: dict[str, dict[str, float]] = {name: {} for name in to_run}
    recorded = 0  # stages are recorded in plan order, once their jobs and earlier ones are done

    def begin(name: str) -> float:
        if name not in started:
            started[name] = time.perf_counter()
            what = next(w for n, w, _ in plan if n == name)
            log(f"stage {name}: {what}" if what else f"stage {name}")
        return started[name]

    def on_start(key) -> None:
        begin(stage_of[key])
        job_started[key] = time.perf_counter()

    def record_finished() -> None:
        nonlocal recorded
        while recorded < len(to_run) and remaining[to_run[recorded]] == 0:
            name = to_run[recorded]
            first = begin(name)  # a stage without jobs (the report) starts here
            outputs = next(f for n, _, f in plan if n == name)(results)
            now = time.perf_counter()
            stages.finish(
                name, outputs, now - first, ended_at_s=now - clock, jobs_s=job_seconds[name]
            )
            recorded += 1

    def on_done(key, result) -> None:
        results[key] = result
        job = "/".join(map(str, key[1:]))  # e.g. "ensemble/0", "1/3/white-box"
        job_seconds[stage_of[key]][job] = round(time.perf_counter() - job_started[key], 2)
        remaining[stage_of[key]] -= 1
        if bar is not None:
            bar.update(1)
            bar.set_postfix_str(f"{stage_of[key]} {job} done")
        record_finished()

    try:
        record_finished()  # stages without jobs at the start (a lone report)
        run_tasks(pool, tasks, on_done=on_done, on_start=on_start)
        record_finished()
    finally:
        pool.close()
        if bar is not None:
            bar.close()
    return out / "report.md"


@dataclass(frozen=True)
class Stage:
    """One stage of the pipeline: the stages whose outputs it reads (``after``) and the
    settings of ``run.json`` it depends on (``train``, ``eval.<field>``, ``seeds``, …)."""

    name: str
    after: tuple[str, ...]
    settings: tuple[str, ...]


#: The evaluation settings each job of a stage reads (the jobs above, one per stage).
_CALIBRATION = (
    "eval.scenario",
    "eval.eps",
    "eval.pgd_steps",
    "eval.samplers",
    "eval.switch_every",
    "eval.window",
    "eval.fw_steps",
    "eval.calibration_states",
    "eval.steps_per_segment",
    "eval.discount",
    "eval.condition_episodes",
)
_EVALUATION = (
    "eval.scenario",
    "eval.episodes",
    "eval.episode_seed",
    "eval.eps",
    "eval.pgd_steps",
    "eval.gnss",
    "eval.threat_models",
    "eval.samplers",
    "eval.modes",
    "eval.switch_every",
    "eval.window",
    "eval.online_eps",
    "eval.fw_steps",
    "eval.baselines",
    "eval.shield",
)
_CAMPAIGNS = (
    "eval.campaigns",
    "eval.campaign_replicas",
    "eval.campaign_sampler",
    "eval.pgd_steps",
    "eval.switch_every",
    "eval.window",
    "eval.condition_episodes",
)
#: The pipeline as a graph, in an order that respects it. A stage runs again when it is not
#: recorded as done with intact outputs, when a setting it depends on changed, or when a
#: stage it reads from runs again; the others are skipped. A change of the training
#: settings needs another output directory.
STAGES = (
    Stage("train", (), ("preset", "seeds", "train", "eval.baselines")),
    Stage("calibrate", ("train",), _CALIBRATION),
    Stage("evaluate", ("train", "calibrate"), _EVALUATION),
    Stage("campaign", ("calibrate",), _CAMPAIGNS),
    Stage("report", ("train", "calibrate", "evaluate", "campaign"), ("eval", "shield")),
)


def stage_settings(run: Mapping[str, Any] | None, stage: Stage) -> dict[str, Any]:
    """The values of ``run.json`` that ``stage`` depends on."""
    out: dict[str, Any] = {}
    for name in stage.settings:
        section, _, field_name = name.partition(".")
        value = (run or {}).get(section)
        out[name] = (value or {}).get(field_name) if field_name else value
    return out


def stages_to_run(
    stages: _Stages,
    old: Mapping[str, Any] | None,
    run: Mapping[str, Any],
    log: Callable[[str], None] = print,
) -> list[str]:
    """The stages of :data:`STAGES` to run (in order), each skipped one logged with why it
    is skipped and each one to run with why it runs."""
    to_run: list[str] = []
    for stage in STAGES:
        upstream = [a for a in stage.after if a in to_run]
        changed = [
            k
            for k, v in stage_settings(run, stage).items()
            if old is not None and stage_settings(old, stage)[k] != v
        ]
        done = stages.valid(stage.name)
        if done and upstream:
            log(f"stage {stage.name}: runs again ({', '.join(upstream)} run again)")
        elif done and changed:
            log(f"stage {stage.name}: runs again ({', '.join(changed)} changed)")
        elif done:
            log(f"stage {stage.name}: done (skipped)")
            continue
        to_run.append(stage.name)  # not done yet, its outputs changed, or it must run again
    return to_run


def _machine() -> str:
    """``<CPU model>, <n> cores, <OS>`` for the report (what the wall times were measured on)."""
    import os

    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{model}, {os.cpu_count()} cores, {platform.system()} {platform.release()}"


def _torch_version() -> str:
    import torch

    return torch.__version__
