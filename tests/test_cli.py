"""The ``skyshield`` command line as a user runs it."""

import csv
import json
import subprocess
import sys

import pytest

from skyshield.cli import main


def test_fly_writes_table_csv_and_figure(tmp_path, capsys):
    out = tmp_path / "fly"
    assert (
        main(
            [
                "fly",
                "--scenario",
                "test",
                "--episodes",
                "3",
                "--seed",
                "7",
                "--out",
                str(out),
                "--figures",
                "2",
            ]
        )
        == 0
    )
    printed = capsys.readouterr().out
    assert "min sep" in printed and "conflict-free" in printed
    rows = list(csv.DictReader((out / "episodes.csv").open()))
    assert [int(r["seed"]) for r in rows] == [7, 8, 9]
    assert {"total_reward", "conflicts", "min_separation", "reached_goal", "steps"} <= set(rows[0])
    for k in range(2):
        png = out / f"trajectory_ep{k:03d}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not (out / "trajectory_ep002.png").exists()


def test_fly_accepts_a_scenario_file(tmp_path):
    path = tmp_path / "one.toml"
    path.write_text("[[obstacles]]\nradius = 1.0\npath = 7\n")
    assert (
        main(["fly", "--scenario", str(path), "--out", str(tmp_path / "o"), "--figures", "0"]) == 0
    )
    assert (tmp_path / "o" / "episodes.csv").exists()


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["fly", "--episodes", "0"], "--episodes: expected a positive integer"),
        (["fly", "--episodes", "many"], "--episodes: expected a positive integer"),
        (["fly", "--seed", "-1"], "--seed: expected a non-negative integer"),
        (["fly", "--scenario", "mars"], "unknown scenario 'mars'"),
        (["fly", "--scenario", "missing.toml"], "does not exist"),
        (["fly", "--planner-params", "1", "2", "9"], "planner parameters must be in"),
        (["fly", "--planner-params", "1", "nan", "1"], "expected a finite number"),
        (["fly", "--figures", "-1"], "--figures: must be ≥ 0"),
        (["fly", "--attack", "pgd"], "unknown navigation attack 'pgd'"),
        (["fly", "--attack-onset", "5"], "--attack-onset needs --attack"),
        (["fly", "--attack", "ghost-intruder", "--attack-onset", "5"], "GNSS spoofers only"),
        (["fly", "--attack", "gnss-drift", "--attack-onset", "-1"], "must be ≥ 0"),
        (["fly", "--warp"], "unrecognized arguments: --warp"),
        (["jump"], "invalid choice: 'jump'"),
        (["fly", "--policy", "nowhere"], "agent directory 'nowhere' does not exist"),
        (["train"], "the following arguments are required: --algo"),
        (["train", "--algo", "sac"], "unknown algorithm 'sac'"),
        (["train", "--algo", "ar-ddpg"], "ar-ddpg needs --alpha in (0, 1)"),
        (["train", "--algo", "ar-ddpg", "--alpha", "1.5"], "alpha must lie in (0, 1)"),
        (["train", "--algo", "ddpg", "--alpha", "0.2"], "ddpg has no adversary"),
        (["train", "--algo", "ddpg", "--preset", "huge"], "unknown preset 'huge'"),
        (["train", "--algo", "ddpg", "--set", "gamma=1.5"], "gamma must lie in (0, 1)"),
        (["train", "--algo", "ddpg", "--set", "episodes=ten"], "episodes must be an integer"),
        (["train", "--algo", "ddpg", "--set", "colour=red"], "unknown key 'colour'"),
        (["train", "--algo", "ddpg", "--set", "gamma"], "must look like key=value"),
        (["train", "--algo", "ddpg", "--set", "hidden=[0, 4]"], "hidden must be"),
        (
            ["train", "--algo", "ddpg", "--set", "preconditioner=adam"],
            "preconditioner must be one of moments, rmsprop",
        ),
        (["train", "--algo", "ddpg", "--config", "missing.toml"], "does not exist"),
        (["train", "--algo", "ddpg", "--resume", "--out", "empty"], "no checkpoint"),
        (["ensemble", "--seeds", "0"], "--seeds: expected a positive integer"),
        (["calibrate"], "the following arguments are required: --ensemble"),
        (["calibrate", "--ensemble", "empty"], "is not an ensemble directory"),
        (["calibrate", "--ensemble", "empty", "--sampler", "oracle"], "unknown sampler"),
        (["calibrate", "--ensemble", "empty", "--mode", "psychic"], "invalid choice"),
        (["calibrate", "--ensemble", "empty", "--states", "0"], "expected a positive integer"),
        (["fly", "--policy", "empty"], "no checkpoint"),
        (["ensemble", "--set", "alphas=[0.1, 1.0]"], "alphas must be"),
        ([], "the following arguments are required"),
    ],
)
def test_bad_arguments_exit_2_with_one_line(argv, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "empty").mkdir()
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("skyshield: error: ") and message in err
    assert len(err.splitlines()) == 1


def test_a_policy_that_is_a_file_says_so(tmp_path, capsys):
    target = tmp_path / "agent.json"
    target.write_text("{}")
    assert main(["fly", "--policy", str(target), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "is a file; an agent is a directory" in err and len(err.strip().splitlines()) == 1


def test_fly_says_when_it_replaces_an_earlier_run(tmp_path, capsys):
    argv = ["fly", "--episodes", "1", "--figures", "0", "--out", str(tmp_path)]
    assert main(argv) == 0
    assert "it replaces the earlier" not in capsys.readouterr().out
    assert main(argv) == 0
    assert "it replaces the earlier run's" in capsys.readouterr().out


def test_out_path_that_is_a_file_is_rejected(tmp_path, capsys):
    target = tmp_path / "file"
    target.write_text("x")
    assert main(["fly", "--out", str(target)]) == 2
    assert "not a directory" in capsys.readouterr().err


def test_console_script_has_no_traceback_on_bad_input():
    done = subprocess.run(
        [sys.executable, "-m", "skyshield.cli", "fly", "--scenario", "mars"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 2
    assert "Traceback" not in done.stderr and "unknown scenario" in done.stderr


def test_train_then_fly_the_trained_policy(tmp_path, capsys):
    out = tmp_path / "nr"
    train = ["train", "--algo", "nr-mdp", "--preset", "smoke", "--seed", "1"]
    train += ["--set", "episodes=6", "--out", str(out)]
    assert main([*train, "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "nr-mdp-alpha0.1" in printed and "skyshield fly --policy" in printed
    saved = json.loads((out / "config.json").read_text())
    assert saved["config"]["episodes"] == 6 and saved["spec"]["alpha"] == 0.1
    assert (out / "learning_curve.png").read_bytes()[:4] == b"\x89PNG"
    assert (
        main(
            [
                "fly",
                "--policy",
                str(out),
                "--episodes",
                "2",
                "--figures",
                "0",
                "--out",
                str(tmp_path / "fly"),
            ]
        )
        == 0
    )
    assert "TrainedAgent('nr-mdp-alpha0.1'" in capsys.readouterr().out
    assert main(train) == 2  # the same directory again
    assert "already holds a training run" in capsys.readouterr().err


def test_config_file_and_overrides_are_applied_in_order(tmp_path, capsys):
    config = tmp_path / "cfg.yaml"
    config.write_text("episodes: 7\nexploration_episodes: 5\ngamma: 0.95\n")
    out = tmp_path / "run"
    assert (
        main(
            [
                "train",
                "--algo",
                "ddpg",
                "--preset",
                "smoke",
                "--config",
                str(config),
                "--set",
                "gamma=0.9",
                "--out",
                str(out),
                "--no-progress",
            ]
        )
        == 0
    )
    saved = json.loads((out / "config.json").read_text())["config"]
    assert (saved["episodes"], saved["gamma"]) == (7, 0.9)
    bad = tmp_path / "bad.toml"
    bad.write_text("batch_size = 'big'\n")
    assert (
        main(["train", "--algo", "ddpg", "--config", str(bad), "--out", str(tmp_path / "x")]) == 2
    )
    assert "bad.toml" in capsys.readouterr().err


def test_ensemble_writes_manifest_members_and_figures(tmp_path, capsys):
    out = tmp_path / "ens"
    assert main(["ensemble", "--preset", "smoke", "--out", str(out), "--no-progress"]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert [m["alpha"] for m in manifest["members"]] == [0.0, 0.1, 0.2]
    assert {r["alpha"] for r in manifest["delta_h"]} == {0.0, 0.1, 0.2}
    for name in ("fig5_learning_curves.png", "fig6_delta_h.png"):
        assert (out / "figures" / name).read_bytes()[:4] == b"\x89PNG"
    for member in manifest["members"]:
        assert (out / member["directory"] / "agent.json").is_file()
    assert "delta_H" in capsys.readouterr().out


def test_fly_under_navigation_attacks_on_the_realistic_scenario(tmp_path, capsys):
    out = tmp_path / "ghost"
    argv = ["fly", "--scenario", "realistic", "--episodes", "3", "--figures", "0"]
    assert main([*argv, "--attack", "ghost-intruder", "--track-check", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "GhostIntruder" in printed and "GNSS integrity alarms 0/3" in printed
    header = (out / "episodes.csv").read_text().splitlines()[0]
    assert "integrity_alarm" in header
    drift = ["--attack", "gnss-drift", "--attack-onset", "30", "--out", str(tmp_path / "drift")]
    assert main([*argv, *drift]) == 0
    assert "GNSS integrity alarms 3/3" in capsys.readouterr().out


def test_every_shield_setting_is_reachable_from_the_command_line(tmp_path, capsys):
    import json

    from skyshield.safety import ShieldConfig

    settings = tmp_path / "shield.toml"
    settings.write_text("horizon = 40\nenvelope = [4, 2]\n")
    config = ShieldConfig.from_sources(settings, ["margin=0.3"])
    assert (config.horizon, config.envelope, config.margin) == (40, (4.0, 2.0), 0.3)
    out = tmp_path / "enc"
    argv = ["encounters", "--shield-config", str(settings), "--shield-set", "margin=0.3"]
    argv += ["--encounters", "2", "--shard-size", "2", "--no-progress", "--out", str(out)]
    assert main(argv) == 0
    recorded = json.loads((out / "run.json").read_text())["shield"]
    assert (recorded["horizon"], recorded["margin"], recorded["envelope"]) == (40, 0.3, [4.0, 2.0])
    capsys.readouterr()
    for bad, message in (("horzon=3", "unknown key 'horzon'"), ("margin=-1", "margin must be")):
        assert main(["fly", "--shield-set", bad, "--out", str(tmp_path / "fly")]) == 2
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1


def test_the_parser_imports_neither_torch_nor_numba():
    """``--help``, ``--version``, ``models`` and usage errors start in a fraction of a second:
    the parser reads its names from ``skyshield.names``, and importing the package is lazy."""
    code = (
        "import sys, skyshield.cli as c; c.build_parser(); "
        "print(sorted(m for m in ('torch', 'numba', 'scipy') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
    usage = subprocess.run(
        [sys.executable, "-m", "skyshield.cli", "fly", "--bogus"], capture_output=True, text=True
    )
    assert usage.returncode == 2 and "unrecognized arguments: --bogus" in usage.stderr


def test_the_parsers_names_are_the_registries():
    from skyshield import names
    from skyshield.agents.algorithms import ALGORITHMS
    from skyshield.attacks import registry as attacks
    from skyshield.envs.encounters import BUILTIN_MODELS
    from skyshield.envs.scenarios import BUILTIN_SCENARIOS
    from skyshield.evaluation.campaign import BUILTIN_CAMPAIGNS
    from skyshield.evaluation.encounters import STREAMS
    from skyshield.meta.registry import MODES, SAMPLERS
    from skyshield.parallel import EXECUTORS

    assert names.OBSERVATION_ATTACKS == tuple(attacks.OBSERVATION_ATTACKS)
    assert names.SENSOR_ATTACKS == tuple(attacks.SENSOR_ATTACKS)
    assert names.SURVEILLANCE_ATTACKS == tuple(attacks.SURVEILLANCE_ATTACKS)
    assert names.ATTACK_NAMES == tuple(attacks.ATTACK_NAMES)
    assert names.THREAT_MODELS == dict(attacks.THREAT_MODELS)
    assert names.ALGORITHMS == {
        k: (
            a.label,
            a.description,
            ("required" if a.default_alpha is None else a.default_alpha) if a.uses_alpha else None,
        )
        for k, a in ALGORITHMS.items()
    }
    assert names.SAMPLERS == tuple(SAMPLERS) and names.MODES == dict(MODES)
    assert names.SCENARIOS == tuple(BUILTIN_SCENARIOS)
    assert names.ENCOUNTER_MODELS == tuple(BUILTIN_MODELS)
    assert names.STREAMS == tuple(STREAMS) and names.CAMPAIGNS == tuple(BUILTIN_CAMPAIGNS)
    assert names.EXECUTORS == tuple(EXECUTORS)


def test_the_package_imports_its_names_when_first_used():
    code = (
        "import sys, skyshield; assert 'numba' not in sys.modules; "
        "import skyshield.safety, skyshield.rollout; "  # the submodule keeps the function
        "from skyshield import rollout, FixedIFDSPlanner, __version__; "
        "assert callable(rollout) and rollout.__name__ == 'rollout'; "
        "from skyshield.envs import DeconflictionEnv, get_scenario; "
        "import gymnasium as gym; env = gym.make(skyshield.ENV_ID, scenario='test'); "
        "print(__version__, type(env.unwrapped).__name__, 'numba' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    version, env, numba = out.stdout.split()
    assert env == "DeconflictionEnv" and numba == "True" and version.count(".") >= 1


def test_campaign_refuses_an_unknown_sampler_before_loading_anything(capsys, tmp_path):
    argv = ["campaign", "--ensemble", str(tmp_path), "--calibration", str(tmp_path)]
    assert main([*argv, "--schedule", "paper-grid", "--sampler", "oracle"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("skyshield: error: --sampler") and "unknown sampler 'oracle'" in err
