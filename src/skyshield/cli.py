"""The ``skyshield`` command line.

Every expected failure (bad argument, bad config, missing file) prints one line
``skyshield: error: …`` to stderr and exits with code 2, without a traceback.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

from skyshield.errors import SkyShieldError

#: Usage and input errors (a bad argument, a bad file), as CLI conventions have it.
EXIT_USAGE = 2
#: Runtime failures: the machine, not the input (out of memory, a disk or a permission).
EXIT_FAILURE = 1


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error message (no usage dump) and exit code 2."""

    def error(self, message: str):
        raise SkyShieldError(f"{message} (see '{self.prog} --help')")


def _integer_at_least(minimum: int, what: str):
    """An argparse type: an integer ≥ ``minimum``, described as ``what`` in errors."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected {what}, got {value}")
        return value

    return parse


_positive_int = _integer_at_least(1, "a positive integer")
_seed = _integer_at_least(0, "a non-negative integer")


def _finite_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def build_parser() -> argparse.ArgumentParser:
    """The ``skyshield`` parser: one ``_add_<command>`` per command, beside its handler."""
    from skyshield._version import __version__

    parser = _Parser(
        prog="skyshield",
        description="SkyShield: secure tactical UAV deconfliction "
        "(fly, models, export, train, ensemble, calibrate, evaluate, encounters, campaign, "
        "reproduce).",
    )
    parser.add_argument("--version", action="version", version=f"skyshield {__version__}")
    commands = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for add in (
        _add_fly,
        _add_models,
        _add_export,
        _add_train,
        _add_ensemble,
        _add_calibrate,
        _add_evaluate,
        _add_encounters,
        _add_campaign,
        _add_reproduce,
    ):
        add(commands)
    return parser


# ---------------------------------------------------------------------- fly
def _add_fly(commands) -> None:
    from skyshield.names import SENSOR_ATTACKS, SURVEILLANCE_ATTACKS

    fly = commands.add_parser(
        "fly",
        help="fly a policy through a scenario and write a table, CSV and 3D figures",
        description="Fly the fixed-parameter IFDS planner, a trained agent or a meta-policy "
        "(--policy DIR, or a shipped model: --policy pretrained:NAME) through a scenario.",
    )
    _add_policy_argument(fly, "default: the fixed planner")
    _add_scenario_argument(fly, "train")
    fly.add_argument("--episodes", type=_positive_int, default=1, help="episodes (default: 1)")
    fly.add_argument(
        "--seed",
        type=_seed,
        default=0,
        help="seed of the first episode; episode k uses seed+k (default: 0)",
    )
    _add_out_argument(fly, "runs/fly")
    fly.add_argument(
        "--planner-params",
        type=_finite_float,
        nargs=3,
        default=(1.0, 1.5, 1.5),
        metavar=("RHO0", "SIGMA0", "THETA"),
        help="fixed IFDS parameters, each in [0.1, 3] (default: 1 1.5 1.5)",
    )
    fly.add_argument(
        "--figures",
        type=int,
        default=1,
        help="number of episodes to draw as 3D figures (default: 1)",
    )
    fly.add_argument(
        "--no-kinematic-limits", action="store_true", help="turn off the heading/climb-rate limits"
    )
    fly.add_argument(
        "--shield",
        action="store_true",
        help="fly behind the run-time assurance shield (docs/safety.md); the table and the "
        "CSV gain the interventions per episode (and the CSV the escapes and unassured steps)",
    )
    _add_shield_settings(fly)
    fly.add_argument(
        "--attack",
        default=None,
        metavar="NAME",
        help="a black-box attack on a navigation channel: a GNSS spoofer "
        f"({', '.join(SENSOR_ATTACKS)}) or a surveillance attack "
        f"({', '.join(SURVEILLANCE_ATTACKS)})",
    )
    fly.add_argument(
        "--attack-onset",
        type=int,
        default=0,
        metavar="STEPS",
        help="steps after take-off before a GNSS spoofer starts (default: 0)",
    )
    fly.add_argument(
        "--track-check",
        action="store_true",
        help="screen the intruder reports with the plausibility check (kinematic consistency; "
        "the onboard sensor cross-check in the realistic scenario)",
    )
    fly.set_defaults(handler=_fly)


def _navigation_attack(name: str | None, onset: int, seed: int) -> dict:
    """The ``rollout`` keywords of ``fly --attack NAME`` (ConfigError for a bad name)."""
    from skyshield.attacks import (
        SENSOR_ATTACKS,
        SURVEILLANCE_ATTACKS,
        make_sensor,
        make_surveillance_attack,
    )

    if onset < 0:
        raise SkyShieldError(f"--attack-onset: must be ≥ 0, got {onset}")
    if name is None:
        if onset:
            raise SkyShieldError("--attack-onset needs --attack with a GNSS spoofer")
        return {}
    if name in SENSOR_ATTACKS:  # through the registry: a registered attack flies too
        return {"sensor": make_sensor(name, seed=seed, **({"onset": onset} if onset else {}))}
    if name in SURVEILLANCE_ATTACKS:
        if onset:
            raise SkyShieldError("--attack-onset applies to the GNSS spoofers only")
        return {"surveillance_attack": make_surveillance_attack(name)}
    raise SkyShieldError(
        f"--attack: unknown navigation attack {name!r} (choose from "
        f"{', '.join([*SENSOR_ATTACKS, *SURVEILLANCE_ATTACKS])}; observation attacks are "
        "flown by 'skyshield evaluate')"
    )


def _fly(args: argparse.Namespace) -> int:
    from skyshield.envs.render import plot_trajectory, save_figure
    from skyshield.envs.scenarios import get_scenario
    from skyshield.io import atomic_write_csv
    from skyshield.policies import FixedIFDSPlanner
    from skyshield.rollout import EPISODE_FIELDS, rollout

    if args.episodes > 100_000:
        raise SkyShieldError(f"--episodes: at most 100000, got {args.episodes}")
    if args.figures < 0:
        raise SkyShieldError(f"--figures: must be ≥ 0, got {args.figures}")
    _check_out(args.out)
    scenario = get_scenario(args.scenario)
    if args.policy is not None:
        from skyshield.pretrained import load_policy

        policy = load_policy(args.policy)
        _one_torch_thread()
    else:
        policy = FixedIFDSPlanner(*args.planner_params)
    shield = _shield_config(args)
    if shield is not None:
        from skyshield.safety import ShieldedPolicy

        policy = ShieldedPolicy(policy, shield)
    channels = _navigation_attack(args.attack, args.attack_onset, args.seed)
    if args.track_check:
        from skyshield.safety.plausibility import TrackPlausibility

        channels["track_check"] = TrackPlausibility()
    seeds = [args.seed + k for k in range(args.episodes)]
    n_figures = min(args.figures, args.episodes)
    physics = {"kinematic_limits": False} if args.no_kinematic_limits else None
    results, trajectories = rollout(
        policy,
        scenario,
        seeds,
        physics=physics,
        capture=n_figures > 0,
        progress=args.episodes > 1,
        **channels,
    )
    replaced = (args.out / "episodes.csv").is_file()
    args.out.mkdir(parents=True, exist_ok=True)
    rows: list[dict] = [{"episode": k, **r.as_row()} for k, r in enumerate(results)]
    fields: tuple[str, ...] = ("episode", *EPISODE_FIELDS)
    interventions = None
    if shield is not None:
        stats = policy.episode_stats()
        interventions = stats["interventions"]
        counts = ("interventions", "floored", "escapes", "unassured")
        for k, row in enumerate(rows):
            row.update({name: int(stats[name][k]) for name in counts})
            row["predicted_min_separation"] = float(stats["predicted_min_separation"][k])
        fields = (*fields, *counts, "predicted_min_separation")
    csv_path = atomic_write_csv(args.out / "episodes.csv", rows, fields)
    figure_paths = []
    for k in range(n_figures):
        assert trajectories is not None
        figure_paths.append(
            save_figure(plot_trajectory(trajectories[k]), args.out / f"trajectory_ep{k:03d}.png")
        )
    attack = f", under {channels.get('sensor') or channels.get('surveillance_attack')}" * bool(
        args.attack
    )
    print(f"{policy} on the '{scenario.name}' scenario, {args.episodes} episode(s){attack}")
    print(
        f"{'ep':>4} {'seed':>6} {'reward':>9} {'conflicts':>9} {'min sep':>8} "
        f"{'goal':>5} {'steps':>5}" + (f" {'shield':>6}" if interventions is not None else "")
    )
    for k, r in enumerate(results):
        print(
            f"{k:>4} {r.seed:>6} {r.total_reward:>9.2f} {r.conflicts:>9d} "
            f"{r.min_separation:>8.2f} {'yes' if r.reached_goal else 'no':>5} {r.steps:>5d}"
            + (f" {int(interventions[k]):>6d}" if interventions is not None else "")
        )
    if len(results) > 1:
        n = len(results)
        print(
            f"mean reward {sum(r.total_reward for r in results) / n:.2f}, "
            f"conflict-free {sum(r.conflict_free for r in results)}/{n}, "
            f"goal reached {sum(r.reached_goal for r in results)}/{n}"
            + (
                f", GNSS integrity alarms {sum(r.integrity_alarm >= 0 for r in results)}/{n}"
                if scenario.sensors is not None
                else ""
            )
        )
    note = " (it replaces the earlier run's in that directory)" if replaced else ""
    print(f"wrote {csv_path}{note}" + "".join(f"\nwrote {p}" for p in figure_paths))
    return 0


def _add_shield_settings(parser) -> None:
    """``--shield-config FILE`` and ``--shield-set KEY=VALUE`` (either implies --shield)."""
    parser.add_argument(
        "--shield-config",
        type=Path,
        default=None,
        metavar="FILE",
        help="the shield's settings from a TOML/YAML file (keys: the fields of "
        "skyshield.safety.ShieldConfig); implies --shield",
    )
    parser.add_argument(
        "--shield-set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one shield setting, after --shield-config (TOML value: "
        "--shield-set horizon=40); repeatable; implies --shield",
    )


def _shield_config(args: argparse.Namespace):
    """The ShieldConfig the command's shield flags ask for, or None for no shield."""
    if not (args.shield or args.shield_config is not None or args.shield_set):
        return None
    from skyshield.safety import ShieldConfig

    return ShieldConfig.from_sources(args.shield_config, args.shield_set)


# ------------------------------------------------------------------- models
def _add_models(commands) -> None:
    models = commands.add_parser(
        "models",
        help="list the pretrained models shipped with the package, one line of figures each",
        description="List the pretrained models shipped with SkyShield (fly one: skyshield "
        "fly --policy pretrained:NAME), or show one model's manifest.",
    )
    models.add_argument(
        "name", nargs="?", default=None, help="a model to describe in full (default: list all)"
    )
    models.set_defaults(handler=_models)


def _models(args: argparse.Namespace) -> int:
    from skyshield import pretrained

    if args.name is not None:
        _describe_model(pretrained.info(args.name))
        return 0
    models = pretrained.list_models()
    if not models:
        raise SkyShieldError(f"no pretrained models in '{pretrained.ROOT}' (package data missing)")
    width = max(len(m.name) for m in models)
    print(
        f"{len(models)} pretrained models (the paper preset, training seed 0); figures: mean "
        "reward / conflict-free rate, 100 test episodes per cell"
    )
    for model in models:
        print(f"  {model.name:<{width}}  {model.kind:<11}  {model.figures()}")
    print(
        "fly one: skyshield fly --policy pretrained:NAME; details: skyshield models NAME; "
        "export: skyshield export --policy pretrained:NAME"
    )
    return 0


def _describe_model(model) -> None:
    doc = model.manifest
    training = doc.get("training", {})
    trained_at = training.get("trained_at", {})
    print(f"{model.name} ({model.kind}): {model.description}")
    if "arms" in doc:
        print(f"  arms: {', '.join(doc['arms'])}; mode {doc['mode']}, sampler {doc['sampler']}")
    print(f"  source: {training.get('source', '?')} ({training.get('command', '')})")
    print(
        f"  trained at commit {trained_at.get('commit', '?')[:12]}, versions: "
        + ", ".join(f"{k} {v}" for k, v in training.get("versions", {}).items())
    )
    evaluation = doc.get("evaluation", {})
    print(f"  evaluation ({evaluation.get('label', model.name)}): {evaluation.get('protocol', '')}")
    for cell in evaluation.get("this_model", []):
        where = cell["attack"] + (
            f" ε={cell['eps']:g} {cell['threat_model']}" if cell["attack"] == "pgd" else ""
        )
        print(
            f"    {where:<22} reward {cell['total_reward_mean']:7.2f} "
            f"[{cell['total_reward_low']:.2f}, {cell['total_reward_high']:.2f}]  conflict-free "
            f"{100 * cell['conflict_free_mean']:3.0f}%"
        )
    for name, figures in evaluation.get("campaigns", {}).items():
        print(
            f"    {name:<22} reward {figures['adaptive_reward']:7.2f} (calibrated DTS "
            f"{figures['calibrated_reward']:.2f}, best fixed member "
            f"{figures['best_fixed_reward']:.2f})"
        )
    print(f"  files: {model.directory}")


# ------------------------------------------------------------------- export
def _add_export(commands) -> None:
    export = commands.add_parser(
        "export",
        help="export a trained member's actor to ONNX, or a meta-policy as an ONNX bundle",
        description="Write a trained agent's actor as DIR/<name>.onnx (raw observation in, IFDS "
        "parameters out: normalisation and action scaling inside the graph), or a meta-policy "
        "as a bundle in DIR (member models and bundle.json; fly it with "
        "examples/fly_onnx_bundle.py). Checks each model against the torch actor with "
        "onnxruntime. Needs the 'export' extra.",
    )
    _add_policy_argument(export, "required", required=True)
    _add_out_argument(export, "runs/export")
    export.add_argument(
        "--opset",
        type=_integer_at_least(17, "an opset ≥ 17"),
        default=17,
        help="ONNX opset (default: 17)",
    )
    export.set_defaults(handler=_export)


def _export(args: argparse.Namespace) -> int:
    from skyshield.export.actor import PARITY_TOLERANCE, export_actor, parity, require_onnx
    from skyshield.meta.policy import MetaPolicy
    from skyshield.pretrained import load_policy

    require_onnx()
    _check_out(args.out)
    policy = load_policy(args.policy)
    _one_torch_thread()
    if isinstance(policy, MetaPolicy):
        from skyshield.export.bundle import MEMBERS_DIR, export_bundle

        path = export_bundle(policy, args.out, args.opset)
        if policy.mode != "calibrated":
            needs = {
                "online": "the critics and a Frank–Wolfe attack per decision",
                "adaptive": "its attack detector and condition table",
            }[policy.mode]
            print(
                f"note: the bundle flies the calibrated mode (this meta-policy's is "
                f"'{policy.mode}', which needs {needs}, not exported)",
                file=sys.stderr,
            )
        models = [(arm, args.out / MEMBERS_DIR / f"{arm.name}.onnx") for arm in policy.arms]
    else:
        path = export_actor(policy, args.out / f"{policy.name}.onnx", args.opset)
        models = [(policy, path)]
    for agent, model_path in models:
        print(f"wrote {model_path}")
        try:
            check = parity(agent, model_path)
        except SkyShieldError as exc:  # no onnxruntime: the model is written, unchecked
            print(f"  not checked: {exc}")
            continue
        print(
            f"  onnxruntime vs torch on {check['observations']} observations: max |Δ params| "
            f"{check['max_abs_diff_params']:.1e}, max |Δ action| {check['max_abs_diff_action']:.1e}"
        )
        if not check["max_abs_diff_params"] <= PARITY_TOLERANCE:
            raise SkyShieldError(
                f"'{model_path}' differs from the torch actor by "
                f"{check['max_abs_diff_params']:.1e} on the parameters (more than "
                f"{PARITY_TOLERANCE:g}); do not deploy it"
            )
    if isinstance(policy, MetaPolicy):
        print(f"wrote {path} (fly it: python examples/fly_onnx_bundle.py {args.out})")
    return 0


# -------------------------------------------------------------------- train
def _add_train(commands) -> None:
    from skyshield.names import ALGORITHMS

    train = commands.add_parser(
        "train",
        help="train one agent (" + ", ".join(label for label, _, _ in ALGORITHMS.values()) + ")",
        description="Train one agent and write its weights, logs and learning curve.",
    )
    train.add_argument(
        "--algo",
        required=True,
        metavar="NAME",
        help="; ".join(f"{name}: {what}" for name, (_, what, _) in ALGORITHMS.items()),
    )
    alphas = [f"{name}: {a}" for name, (_, _, a) in ALGORITHMS.items() if a is not None]
    train.add_argument(
        "--alpha",
        type=_finite_float,
        default=None,
        help=f"adversary weight α in (0, 1) ({'; '.join(alphas)})",
    )
    _add_training_arguments(train, "runs/train")
    train.set_defaults(handler=_train)


def _train(args: argparse.Namespace) -> int:
    from skyshield.agents.algorithms import make_spec
    from skyshield.agents.trainer import train
    from skyshield.evaluation.figures import learning_curves

    config = _resolved_config(args)
    spec = make_spec(args.algo, args.seed, args.alpha)
    (result,) = train([spec], config, [args.out], resume=args.resume, progress=not args.no_progress)
    figure = learning_curves(
        {spec.name: [result.training_rewards]},
        args.out / "learning_curve.png",
        config.exploration_episodes,
    )
    explo, exploit = result.exploration_rewards, result.exploitation_rewards
    print(
        f"{spec.name}: {len(result.episodes)} episodes, {result.env_steps} env steps, "
        f"{result.wall_s:.1f} s"
    )
    if explo.size and exploit.size:
        print(
            f"  training reward: exploration mean {explo.mean():.2f}, last 10 episodes "
            f"{result.training_rewards[-10:].mean():.2f}"
        )
    print(
        f"  evaluation ({len(result.evaluation)} episodes): mean reward "
        f"{result.eval_reward:.2f}, conflict-free "
        f"{sum(r['conflict_free'] for r in result.evaluation)}/{len(result.evaluation)}"
    )
    print(f"wrote {args.out}/agent.json (fly it: skyshield fly --policy {args.out})")
    print(f"wrote {figure}")
    return 0


# ----------------------------------------------------------------- ensemble
def _add_ensemble(commands) -> None:
    ensemble = commands.add_parser(
        "ensemble",
        help="train the AR-DDPG ensemble over α and its DDPG reference",
        description="Algorithm 1: train DDPG and AR-DDPG for each α, keep members while the "
        "reward-entropy gap ΔH exceeds H_th, write the ensemble directory.",
    )
    _add_training_arguments(ensemble, "runs/ensemble")
    ensemble.add_argument(
        "--seeds", type=_positive_int, default=1, help="training seeds SEED … SEED+N−1 (default: 1)"
    )
    ensemble.add_argument(
        "--sequential",
        action="store_true",
        help="train one α after another (stop at the first dropped α) "
        "instead of all members together",
    )
    ensemble.set_defaults(handler=_ensemble)


def _ensemble(args: argparse.Namespace) -> int:
    import csv

    from skyshield.agents.ensemble import build_ensemble
    from skyshield.evaluation.figures import delta_h_figure, learning_curves

    config = _resolved_config(args)
    seeds = [args.seed + k for k in range(args.seeds)]
    manifest = build_ensemble(
        config,
        seeds,
        args.out,
        together=not args.sequential,
        resume=args.resume,
        progress=not args.no_progress,
    )
    curves: dict[str, list[list[float]]] = {}
    for member in manifest["members"]:
        label = "DDPG" if member["algorithm"] == "ddpg" else f"AR-DDPG α={member['alpha']:g}"
        with open(args.out / member["directory"] / "episodes.csv", encoding="utf-8") as f:
            curves.setdefault(label, []).append([float(r["reward"]) for r in csv.DictReader(f)])
    figures = [
        learning_curves(
            curves, args.out / "figures" / "fig5_learning_curves.png", config.exploration_episodes
        ),
        delta_h_figure(
            manifest["delta_h"], config.entropy_threshold, args.out / "figures" / "fig6_delta_h.png"
        ),
    ]
    print(f"{'alpha':>6} {'delta_H':>8} {'kept':>5}")
    for row in manifest["delta_h"]:
        gap = "n/a" if row["delta_h"] is None else f"{row['delta_h']:.3f}"
        print(f"{row['alpha']:>6g} {gap:>8} {'yes' if row['kept'] else 'no':>5}")
    print(f"wrote {args.out}/manifest.json" + "".join(f"\nwrote {p}" for p in figures))
    return 0


# ---------------------------------------------------------------- calibrate
def _add_calibrate(commands) -> None:
    from skyshield.names import MODES, SAMPLERS

    calibrate = commands.add_parser(
        "calibrate",
        help="calibrate the meta-policy on a trained ensemble (paper §5.1)",
        description="Measure self-induced value shifts over the ε schedule, run every sampler "
        "on the piecewise-stationary bandit, write figures and a meta-policy.",
    )
    _add_ensemble_argument(calibrate, "an ensemble directory (from 'skyshield ensemble')")
    _add_out_argument(calibrate, "runs/calibration")
    calibrate.add_argument(
        "--sampler",
        default="dts",
        metavar="NAME",
        help=f"sampler of the written meta-policy: {', '.join(SAMPLERS)} (default: dts)",
    )
    calibrate.add_argument(
        "--mode",
        default="calibrated",
        choices=tuple(MODES),
        help=f"mode of the written meta-policy: {_described(MODES)} (default: calibrated)",
    )
    calibrate.add_argument(
        "--states",
        type=_positive_int,
        default=1024,
        help="states of the value distributions (default: 1024)",
    )
    calibrate.add_argument(
        "--switch-every",
        type=_positive_int,
        default=10,
        help="steps between the meta-policy's decisions (default: 10)",
    )
    calibrate.add_argument(
        "--condition-episodes",
        type=_seed,
        default=None,
        metavar="N",
        help="calibration flights per arm and condition (clean, white-box PGD at each "
        "--condition-eps) for the adaptive mode's condition table, conditions.json; 0 skips "
        "it (default: 20 with --mode adaptive, else 0)",
    )
    calibrate.add_argument(
        "--condition-eps",
        type=_finite_float,
        nargs="+",
        default=[0.5, 1.0, 1.5, 2.0, 2.5],
        metavar="EPS",
        help="PGD budgets of the condition table (default: 0.5 1 1.5 2 2.5)",
    )
    calibrate.add_argument("--seed", type=_seed, default=0, help="seed (default: 0)")
    calibrate.set_defaults(handler=_calibrate)


def _calibrate(args: argparse.Namespace) -> int:
    from skyshield.agents.ensemble import load_kept_members
    from skyshield.meta import build_meta_policy, calibrate, collect_states
    from skyshield.meta.calibration import write_calibration
    from skyshield.meta.registry import check_sampler_name

    _option("--sampler", check_sampler_name, args.sampler)
    _check_out(args.out)
    reference, members, warning = load_kept_members(args.ensemble)
    if warning:
        print(warning, file=sys.stderr)
    if any(e <= 0 for e in args.condition_eps):
        raise SkyShieldError("--condition-eps: budgets must be > 0")
    states = collect_states(reference, reference.config.scenario, args.states, seed=args.seed)
    result = calibrate(reference, members, states, seed=args.seed)
    written = write_calibration(result, args.out)
    episodes = args.condition_episodes
    if episodes is None:
        episodes = 20 if args.mode == "adaptive" else 0
    conditions = None
    if episodes:
        from skyshield.meta.conditions import calibrate_conditions

        conditions = calibrate_conditions(
            reference,
            members,
            "test",
            args.condition_eps,
            episodes=episodes,
            switch_every=args.switch_every,
            seed=args.seed,
        )
        written.append(conditions.save(args.out))
    meta = build_meta_policy(
        reference,
        members,
        posterior=result.posteriors[args.sampler],
        mode=args.mode,
        switch_every=args.switch_every,
        seed=args.seed,
        conditions=conditions,
    )
    meta_path = meta.save(args.out / "meta-policy")
    labels = ["DDPG" if a.alpha == 0 else f"α={a.alpha:g}" for a in meta.arms]
    print("W1 value shift d per arm (least shifted marked *)")
    print(f"{'eps':>5} " + " ".join(f"{label:>8}" for label in labels))
    for eps, d in zip(result.schedule, result.shifts, strict=True):
        best = int(d.argmin())
        print(
            f"{eps:>5g} "
            + " ".join(f"{x:>7.3f}{'*' if k == best else ' '}" for k, x in enumerate(d))
        )
    print("final regret: " + ", ".join(f"{k} {v[-1]:.1f}" for k, v in result.regret.items()))
    print(
        "".join(f"wrote {p}\n" for p in written) + f"wrote {meta_path} "
        f"(fly it: skyshield fly --policy {args.out / 'meta-policy'})"
    )
    return 0


# ----------------------------------------------------------------- evaluate
def _add_evaluate(commands) -> None:
    from skyshield.names import ATTACK_NAMES, THREAT_MODELS

    evaluate = commands.add_parser(
        "evaluate",
        help="evaluate trained methods under attacks on shared seeded episodes",
        description="Fly every method under every attack × ε on the same episodes; write "
        "results/episodes.csv and results/summary.csv (means with 95% intervals) and print "
        "the summary table.",
    )
    _add_ensemble_argument(evaluate, "ensemble directory (DDPG reference + members)")
    evaluate.add_argument(
        "--baselines",
        type=Path,
        default=None,
        metavar="DIR",
        help="directory of trained baseline agents (one subdirectory each)",
    )
    evaluate.add_argument(
        "--calibration",
        type=Path,
        default=None,
        metavar="DIR",
        help="a 'skyshield calibrate' output: adds the meta-policies",
    )
    evaluate.add_argument(
        "--attack",
        action="append",
        default=None,
        metavar="NAME",
        help=f"{', '.join(ATTACK_NAMES)} (repeatable; default: none and pgd)",
    )
    evaluate.add_argument(
        "--threat-model",
        dest="threat_models",
        action="append",
        default=None,
        choices=tuple(THREAT_MODELS),
        help=f"attacker model of the observation attacks: {_described(THREAT_MODELS)} "
        "(repeatable; default: both)",
    )
    evaluate.add_argument(
        "--eps",
        type=_finite_float,
        nargs="+",
        default=[1.0, 2.0],
        help="budgets of the observation attacks (default: 1 2)",
    )
    evaluate.add_argument(
        "--episodes", type=_positive_int, default=100, help="episodes per cell (default: 100)"
    )
    evaluate.add_argument(
        "--seed", type=_seed, default=1_000_000, help="seed of the first episode (default: 1000000)"
    )
    evaluate.add_argument(
        "--shield",
        action="store_true",
        help="also fly every method behind the run-time assurance shield "
        "('<method> + shield' rows, with the interventions per episode)",
    )
    _add_shield_settings(evaluate)
    _add_scenario_argument(evaluate, "test")
    _add_out_argument(evaluate, "runs/evaluate")
    evaluate.add_argument("--no-progress", action="store_true", help="no progress bar")
    evaluate.set_defaults(handler=_evaluate)


def _evaluate(args: argparse.Namespace) -> int:
    import json

    from skyshield.agents.ensemble import load_kept_members
    from skyshield.attacks import THREAT_MODELS, check_attack_name
    from skyshield.envs.scenarios import get_scenario
    from skyshield.evaluation.config import EvalConfig
    from skyshield.evaluation.harness import AttackSpec, evaluate, write_results
    from skyshield.evaluation.methods import build_methods, load_baselines

    attacks = args.attack or ["none", "pgd"]
    for name in attacks:
        _option("--attack", check_attack_name, name)
    if any(e <= 0 for e in args.eps):
        raise SkyShieldError("--eps: budgets must be > 0")
    if len(set(args.eps)) != len(args.eps):
        raise SkyShieldError(f"--eps: name each budget once, got {args.eps}")
    _check_out(args.out)
    get_scenario(args.scenario)  # an unknown scenario fails before any agent is loaded
    reference, members, warning = load_kept_members(args.ensemble)
    if warning:
        print(warning, file=sys.stderr)
    baselines = {}
    if args.baselines is not None:
        if not args.baselines.is_dir():
            raise SkyShieldError(f"--baselines: '{args.baselines}' is not a directory")
        baselines = load_baselines(args.baselines)
    posteriors = None
    if args.calibration is not None:
        path = args.calibration / "calibration.json"
        if not path.is_file():
            raise SkyShieldError(f"--calibration: no calibration.json in '{args.calibration}'")
        posteriors = json.loads(path.read_text())["posteriors"]
    methods = build_methods(reference, members, baselines, posteriors, EvalConfig())
    specs = []
    for name in attacks:
        if AttackSpec(name).channel == "observation":
            specs += [AttackSpec(name, e) for e in args.eps]
        else:
            specs.append(AttackSpec(name))
    threat_models = tuple(dict.fromkeys(args.threat_models or THREAT_MODELS))
    seeds = [args.seed + k for k in range(args.episodes)]
    shield = _shield_config(args)
    rows = evaluate(
        methods,
        specs,
        seeds,
        scenario=args.scenario,
        surrogate=reference,
        threat_models=threat_models,
        training_seed=reference.spec.seed,
        shield=shield,
        progress=not args.no_progress,
    )
    paths = write_results(rows, args.out)
    print(
        f"{len(methods)} methods × {len(specs)} attack cells × {args.episodes} episodes "
        f"(threat models: {', '.join(threat_models)})"
    )
    _print_summary(args.out / "results" / "summary.csv")
    print("\n".join(f"wrote {p}" for p in paths))
    return 0


def _print_summary(path: Path) -> None:
    """The summary table an evaluation wrote: mean reward and conflict-free rate per method
    and cell, with their 95% intervals (and the shield's share of steps where it flew)."""
    import csv

    with path.open(newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    shielded = any(float(r.get("intervention_rate_mean") or 0) > 0 for r in rows)
    header = f"{'method':<34} {'cell':<26} {'reward [95%]':>24} {'conflict-free [95%]':>24}"
    print(header + (f" {'shield flew':>11}" if shielded else ""))
    for r in rows:
        cell = r["attack"] if r["attack"] == "none" else f"{r['attack']} ε {float(r['eps']):g}"
        if r["threat_model"] not in ("none", "sensor"):
            cell += f" {r['threat_model']}"
        reward = "{:.2f} [{:.2f}, {:.2f}]".format(
            *(float(r[f"total_reward_{k}"]) for k in ("mean", "low", "high"))
        )
        safe = "{:.1f}% [{:.1f}, {:.1f}]".format(
            *(100 * float(r[f"conflict_free_{k}"]) for k in ("mean", "low", "high"))
        )
        line = f"{r['method']:<34} {cell:<26} {reward:>24} {safe:>24}"
        if shielded:
            line += f" {100 * float(r.get('intervention_rate_mean') or 0):>10.1f}%"
        print(line)


# --------------------------------------------------------------- encounters
def _add_encounters(commands) -> None:
    from skyshield.names import ENCOUNTER_MODELS as BUILTIN_MODELS
    from skyshield.names import OBSERVATION_ATTACKS, SENSOR_ATTACKS, STREAMS, SURVEILLANCE_ATTACKS

    attacks = ("none", *OBSERVATION_ATTACKS, *SENSOR_ATTACKS, *SURVEILLANCE_ATTACKS)
    encounters = commands.add_parser(
        "encounters",
        help="the safety case: how often policies lose separation over many encounters",
        description="Fly policies (and always the fixed planner) through encounters of an "
        "encounter model and write encounters.csv.gz, safety.json (conflict rates with "
        "Clopper-Pearson intervals, risk ratios, tail estimates), safety.md and the "
        "miss-distance figure. Sharded and resumable: run it again on the same --out.",
    )
    encounters.add_argument(
        "--policy",
        action="append",
        default=None,
        metavar="P",
        help="planner, pretrained:NAME or a trained agent / meta-policy directory "
        "(repeatable; default: planner)",
    )
    encounters.add_argument(
        "--shield", action="store_true", help="also fly every policy behind the shield"
    )
    _add_shield_settings(encounters)
    encounters.add_argument(
        "--model",
        default="standard",
        metavar="NAME|FILE",
        help=f"encounter model: {', '.join(BUILTIN_MODELS)} or a .toml/.yaml file "
        "(default: standard)",
    )
    encounters.add_argument(
        "--set",
        dest="stream",
        default="tuning",
        choices=tuple(STREAMS),
        help="encounter stream: tuning (use freely) or sealed (never choose a setting on it; "
        "default: tuning)",
    )
    encounters.add_argument(
        "--encounters",
        type=_positive_int,
        default=1000,
        help="encounters per cell (default: 1000)",
    )
    encounters.add_argument(
        "--attack",
        action="append",
        default=None,
        metavar="NAME",
        help=f"{', '.join(attacks)} (repeatable; default: none)",
    )
    encounters.add_argument(
        "--eps",
        type=_finite_float,
        default=2.5,
        help="budget of the observation attacks, white-box (default: 2.5)",
    )
    encounters.add_argument(
        "--shard-size",
        type=_positive_int,
        default=1000,
        help="encounters per job and per shard file (default: 1000)",
    )
    encounters.add_argument(
        "--track-check", action="store_true", help="screen the reports with the plausibility check"
    )
    encounters.add_argument(
        "--workers", type=_positive_int, default=1, help="parallel jobs (default: 1)"
    )
    encounters.add_argument(
        "--executor",
        default="local",
        choices=("local", "ray"),
        help="local process pool or Ray (default: local)",
    )
    encounters.add_argument("--no-progress", action="store_true", help="no progress bar")
    _add_out_argument(encounters, "runs/encounters")
    encounters.set_defaults(handler=_encounters)


def _encounters(args: argparse.Namespace) -> int:
    import json

    from skyshield.evaluation.encounters import run_encounters

    if args.eps < 0:
        raise SkyShieldError("--eps: must be ≥ 0")
    _check_out(args.out)
    shield = _shield_config(args)
    path = run_encounters(
        args.policy or ["planner"],
        out=args.out,
        attacks=args.attack or ["none"],
        shield=shield is not None,
        shield_config=shield,
        model=args.model,
        stream=args.stream,
        encounters=args.encounters,
        shard_size=args.shard_size,
        eps=args.eps,
        track_check=args.track_check,
        executor=args.executor,
        workers=args.workers,
        progress=not args.no_progress,
    )
    safety = json.loads(path.read_text(encoding="utf-8"))
    print(f"{safety['set']} stream, model '{safety['model']}':")
    print(f"{'method':<34} {'attack':<16} {'n':>7} {'conflict % [95%]':>22} {'RR vs planner':>20}")
    for r in safety["rows"]:
        if r["intruder_class"] != "all":
            continue
        lo, hi = r["conflict_rate_ci"]
        rr = r["risk_ratio_vs_planner"]
        rr_text = "–" if rr is None else f"{rr:.2f} [{r['risk_ratio_vs_planner_ci'][0]:.2f}, "
        rr_text += "" if rr is None else f"{r['risk_ratio_vs_planner_ci'][1]:.2f}]"
        print(
            f"{r['method']:<34} {r['attack']:<16} {r['encounters']:>7} "
            f"{100 * r['conflict_rate']:>6.2f} [{100 * lo:.2f}, {100 * hi:.2f}]".ljust(0)
            + f" {rr_text:>20}"
        )
    print(f"wrote {path}, {path.with_name('encounters.csv.gz')}, {path.with_name('safety.md')}")
    return 0


# ----------------------------------------------------------------- campaign
def _add_campaign(commands) -> None:
    from skyshield.names import CAMPAIGNS as BUILTIN_CAMPAIGNS

    campaign = commands.add_parser(
        "campaign",
        help="fly an attack campaign: the attack changes while the meta-policy keeps its state",
        description="Fly every ensemble member alone, the adaptive meta-policy and the "
        "calibrated DTS mixture through a campaign (segments of attacks across successive "
        "flights, or within each flight); write campaign.json, flights.csv, the regret "
        "figure and, for a campaign across flights, the recovery figure. Give --ensemble "
        "and --calibration once per training seed.",
    )
    campaign.add_argument(
        "--ensemble",
        type=Path,
        action="append",
        required=True,
        metavar="DIR",
        help="ensemble directory (repeatable: one per training seed)",
    )
    campaign.add_argument(
        "--calibration",
        type=Path,
        action="append",
        required=True,
        metavar="DIR",
        help="the matching 'skyshield calibrate' output (repeatable, same order)",
    )
    campaign.add_argument(
        "--schedule",
        required=True,
        metavar="FILE",
        help=f"campaign TOML file, or a built-in one: {', '.join(BUILTIN_CAMPAIGNS)}",
    )
    campaign.add_argument(
        "--sampler",
        default="glr-klucb",
        metavar="NAME",
        help="sampler of the adaptive meta-policy (default: glr-klucb)",
    )
    campaign.add_argument(
        "--seed", type=_seed, default=0, help="seed of the meta-policies (default: 0)"
    )
    _add_out_argument(campaign, "runs/campaign")
    campaign.set_defaults(handler=_campaign)


def _campaign(args: argparse.Namespace) -> int:
    import json

    from skyshield.agents.ensemble import load_kept_members
    from skyshield.evaluation.campaign import load_campaign, run_campaign, write_campaign
    from skyshield.meta.conditions import CONDITIONS_FILE, ConditionTable
    from skyshield.meta.registry import check_sampler_name

    _option("--sampler", check_sampler_name, args.sampler)
    if len(args.ensemble) != len(args.calibration):
        raise SkyShieldError("give one --calibration per --ensemble, in the same order")
    campaign = load_campaign(args.schedule)
    _check_out(args.out)
    runs, seeds = [], []
    for ensemble, calibration in zip(args.ensemble, args.calibration, strict=True):
        path = calibration / "calibration.json"
        if not path.is_file():
            raise SkyShieldError(f"--calibration: no calibration.json in '{calibration}'")
        reference, members, warning = load_kept_members(ensemble)
        if warning:
            print(warning, file=sys.stderr)
        posterior = json.loads(path.read_text())["posteriors"].get("dts")
        conditions = None
        if (calibration / CONDITIONS_FILE).is_file():
            conditions = ConditionTable.load(calibration)
        else:
            print(
                f"{calibration}: no {CONDITIONS_FILE}: the adaptive meta-policy learns from "
                "the onboard feedback alone ('skyshield calibrate --condition-episodes 20')",
                file=sys.stderr,
            )
        runs.append(
            run_campaign(
                campaign,
                reference,
                members,
                posterior,
                sampler=args.sampler,
                seed=args.seed,
                adaptive_options={"conditions": conditions},
                progress=True,
            )
        )
        seeds.append(reference.spec.seed)
        print(f"{ensemble}: {campaign.total_flights} flights × {campaign.replicas} UAVs")
    paths = write_campaign(args.out, runs, seeds)
    summary = json.loads(paths[0].read_text())
    print(
        f"adaptive {summary['adaptive_reward']:.2f}, "
        f"calibrated {summary['calibrated_reward']:.2f}, "
        f"best fixed {summary['best_fixed_reward']:.2f}, per-segment best "
        f"{summary['segment_best_reward']:.2f}; segment-best fraction "
        f"{summary['segment_best_fraction']:.2f}"
    )
    print("\n".join(f"wrote {p}" for p in paths))
    return 0


# ---------------------------------------------------------------- reproduce
def _add_reproduce(commands) -> None:
    from skyshield.names import EXECUTORS

    reproduce = commands.add_parser(
        "reproduce",
        help="train, calibrate, evaluate and report: the paper end to end",
        description="Reproduce the paper: ensemble and baselines per seed, calibration, "
        "evaluation under attack, figures and report. Re-running resumes.",
    )
    _add_preset_argument(reproduce)
    _add_out_argument(reproduce, "runs/reproduce")
    reproduce.add_argument(
        "--seeds",
        type=_positive_int,
        default=1,
        help="training seeds FIRST … FIRST+N−1 (default: 1)",
    )
    reproduce.add_argument(
        "--first-seed",
        type=_seed,
        default=0,
        metavar="FIRST",
        help="the first training seed (default: 0)",
    )
    reproduce.add_argument(
        "--executor",
        default="local",
        choices=EXECUTORS,
        help="where independent jobs run (default: local)",
    )
    reproduce.add_argument(
        "--workers", type=_positive_int, default=1, help="parallel jobs (default: 1)"
    )
    reproduce.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a training config field",
    )
    reproduce.add_argument(
        "--eval-set",
        dest="eval_overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override an evaluation config field",
    )
    reproduce.add_argument("--no-progress", action="store_true", help="no progress bar")
    reproduce.add_argument(
        "--shield",
        action="store_true",
        help="also evaluate every method behind the run-time assurance shield "
        "('<method> + shield' rows; the same as --eval-set shield=true)",
    )
    reproduce.set_defaults(handler=_reproduce)

    report = commands.add_parser(
        "report",
        help="write a reproduction's report again, or pool runs over other training seeds",
        description="With one RUN: write its report again from its files with the current "
        "rules (figures whose inputs the folder lacks are kept). With several RUNs of the "
        "same settings over disjoint training seeds (reproduce --first-seed): pool them into "
        "--out and report on every seed together.",
    )
    report.add_argument("runs", nargs="+", metavar="RUN", help="reproduction directories")
    report.add_argument(
        "--out", type=Path, default=None, help="the pooled run's directory (several RUNs)"
    )
    report.set_defaults(handler=_report)


def _reproduce(args: argparse.Namespace) -> int:
    from skyshield.evaluation.reproduce import reproduce

    _check_out(args.out)
    report = reproduce(
        args.preset,
        args.out,
        seeds=args.seeds,
        first_seed=args.first_seed,
        executor=args.executor,
        workers=args.workers,
        train_overrides=args.overrides,
        eval_overrides=[*args.eval_overrides, *(["shield=true"] if args.shield else [])],
        progress=not args.no_progress,
    )
    print(f"report: {report} (and {report.with_suffix('.html')})")
    return 0


def _report(args: argparse.Namespace) -> int:
    from skyshield.evaluation.pool import pool_runs, regenerate_report

    if len(args.runs) == 1:
        if args.out is not None:
            raise SkyShieldError("--out is for pooling several runs; one RUN is reported in place")
        report = regenerate_report(args.runs[0])
    else:
        if args.out is None:
            raise SkyShieldError("pooling several runs needs --out DIR")
        _check_out(args.out)
        report = pool_runs(args.runs, args.out)
    print(f"report: {report} (and {report.with_suffix('.html')})")
    return 0


# ------------------------------------------------------------- shared options
def _add_preset_argument(parser: argparse.ArgumentParser) -> None:
    from skyshield.config import PRESETS

    names = list(PRESETS)
    parser.add_argument(
        "--preset",
        default="demo",
        metavar="NAME",
        help=f"{', '.join(names[:-1])} or {names[-1]} (default: demo)",
    )


def _add_out_argument(parser: argparse.ArgumentParser, default: str) -> None:
    parser.add_argument(
        "--out", type=Path, default=Path(default), help=f"output directory (default: {default})"
    )


def _add_scenario_argument(parser: argparse.ArgumentParser, default: str) -> None:
    from skyshield.names import SCENARIOS

    names = list(SCENARIOS)
    parser.add_argument(
        "--scenario",
        default=default,
        help=f"{', '.join(names)}, or a scenario .toml/.yaml file (default: {default})",
    )


def _add_policy_argument(
    parser: argparse.ArgumentParser, default: str, required: bool = False
) -> None:
    parser.add_argument(
        "--policy",
        default=None,
        required=required,
        metavar="DIR|pretrained:NAME",
        help="a trained agent (from 'skyshield train') or meta-policy (from 'skyshield "
        "calibrate') directory, or a shipped model, e.g. pretrained:meta-dts ('skyshield "
        f"models' lists them); {default}",
    )


def _one_torch_thread() -> None:
    """Fly and export run a policy's networks on batches of a few hundred rows at most,
    which one thread computes fastest (a second one only contends, badly on a loaded
    machine: docs/deployment.md)."""
    import torch

    torch.set_num_threads(1)


def _add_ensemble_argument(parser: argparse.ArgumentParser, what: str) -> None:
    parser.add_argument("--ensemble", type=Path, required=True, metavar="DIR", help=what)


def _described(registry: Mapping[str, str]) -> str:
    """``name: description; …`` for a registry of one-line descriptions."""
    return "; ".join(f"{name}: {what}" for name, what in registry.items())


def _option(flag: str, check, value) -> None:
    """``check(value)``, its ConfigError reported against ``flag``."""
    from skyshield.errors import ConfigError

    try:
        check(value)
    except ConfigError as exc:
        raise SkyShieldError(f"{flag}: {exc}") from None


def _add_training_arguments(parser: argparse.ArgumentParser, default_out: str) -> None:
    _add_preset_argument(parser)
    parser.add_argument(
        "--config",
        type=Path,
        default=None,
        metavar="FILE",
        help="TOML/YAML file of config fields, applied over the preset",
    )
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one config field (repeatable)",
    )
    parser.add_argument("--seed", type=_seed, default=0, help="training seed (default: 0)")
    _add_out_argument(parser, default_out)
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue the interrupted run in --out from its last checkpoint",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _check_out(out: Path) -> None:
    """``--out`` must be a directory or creatable as one (no file on the way)."""
    for path in (out, *out.parents):
        if path.exists():
            if not path.is_dir():
                raise SkyShieldError(f"--out: '{path}' exists and is not a directory")
            return


def _resolved_config(args: argparse.Namespace):
    from skyshield.config import resolve_config

    _check_out(args.out)
    return resolve_config(args.preset, args.config, args.overrides)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``skyshield`` command; returns the exit code."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        return args.handler(args)
    except SkyShieldError as exc:
        print(f"skyshield: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except BrokenPipeError:  # output piped into e.g. `head`: stop quietly
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except MemoryError:
        print(
            "skyshield: error: out of memory; reduce buffer_size, hidden, num_envs or the "
            "number of episodes/states",
            file=sys.stderr,
        )
        return EXIT_FAILURE
    except OSError as exc:  # unwritable --out, disk full, …: the file and the reason
        where = f" '{exc.filename}'" if exc.filename else ""
        print(f"skyshield: error: cannot access{where}: {exc.strerror or exc}", file=sys.stderr)
        return EXIT_FAILURE
    except KeyboardInterrupt:
        print("skyshield: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
