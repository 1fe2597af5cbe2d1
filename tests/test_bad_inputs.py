"""The bad-input matrix: wrong CLI arguments, config files and scenario files.

Every row must exit with code 2 and print exactly one line, ``skyshield: error: …``, that
names the problem; nothing may raise or print a traceback. (More argument cases, one per
command option, are in test_cli.py and test_reproduce.py.)
"""

from __future__ import annotations

import subprocess
import sys

import pytest

from skyshield.cli import main

# (file name, content) written into the working directory before the command runs.
CONFIG_FILES = {
    "unknown-key.toml": ("colour = 'red'\n", "unknown key 'colour'"),
    "typo-key.yaml": ("epsiodes: 10\n", "unknown key 'epsiodes'"),
    "string-for-int.toml": ("episodes = 'ten'\n", "episodes must be an integer"),
    "float-for-int.toml": ("episodes = 2.5\n", "episodes must be an integer"),
    "bool-for-int.yaml": ("batch_size: true\n", "batch_size must be an integer"),
    "string-for-float.toml": ("gamma = 'high'\n", "gamma must be a number"),
    "list-for-float.yaml": ("tau: [0.1]\n", "tau must be a number"),
    "nan-float.toml": ("critic_lr = nan\n", "critic_lr"),
    "inf-float.toml": ("player_lr = inf\n", "player_lr"),
    "gamma-too-big.toml": ("gamma = 1.5\n", "gamma must lie in (0, 1)"),
    "tau-zero.toml": ("tau = 0.0\n", "tau"),
    "zero-batch.toml": ("batch_size = 0\n", "batch_size must be ≥ 1"),
    "negative-buffer.yaml": ("buffer_size: -5\n", "buffer_size must be ≥ 1"),
    "absurd-buffer.toml": (
        "buffer_size = 100_000_000_000_000\nepisodes = 1_000_000_000_000\n",
        "more than this machine's",
    ),
    "absurd-hidden.toml": ("hidden = [100_000_000, 100_000_000]\n", "more than this machine's"),
    "empty-hidden.toml": ("hidden = []\n", "hidden must be"),
    "zero-width.toml": ("hidden = [64, 0]\n", "hidden must be"),
    "negative-noise.toml": ("noise_std = -1.0\n", "noise_std"),
    "alpha-one.yaml": ("alphas: [0.1, 1.0]\n", "alphas must be"),
    "bad-preconditioner.toml": ("preconditioner = 'adam'\n", "preconditioner must be one of"),
    "bad-update-dtype.toml": ("update_dtype = 'float16'\n", "update_dtype must be one of"),
    "unknown-scenario.toml": ("scenario = 'mars'\n", "unknown scenario 'mars'"),
    "exploration-too-long.toml": (
        "episodes = 5\nexploration_episodes = 9\n",
        "exploration_episodes",
    ),
    "nested-table.toml": ("[hidden]\nwidth = 3\n", "hidden must be"),
    "toml-syntax.toml": ("episodes = \n", "cannot be parsed"),
    "yaml-syntax.yaml": ("episodes: [1,\n", "cannot be parsed"),
    "yaml-list.yaml": ("- 1\n- 2\n", "the top level must be a table"),
    "yaml-scalar.yml": ("42\n", "the top level must be a table"),
    "yaml-empty.yaml": ("", "the top level must be a table"),
    "yaml-python-tag.yaml": (
        "episodes: !!python/object/apply:os.system ['echo pwned']\n",
        "cannot be parsed",
    ),
    "json-file.json": ('{"episodes": 3}', "expected a .toml, .yaml or .yml file"),
    "binary.toml": (b"\xff\xfe\x00\x01garbage", "cannot be parsed"),
}

SCENARIO_FILES = {
    "s-unknown-key.toml": ("[[obstacles]]\nradius = 1.0\npath = 1\ncolour = 'red'\n", "colour"),
    "s-string-radius.toml": ("[[obstacles]]\nradius = 'big'\npath = 1\n", "radius"),
    "s-negative-radius.toml": ("[[obstacles]]\nradius = -1.0\npath = 1\n", "radius"),
    "s-no-radius.toml": ("[[obstacles]]\npath = 1\n", "radius"),
    "s-bad-path.toml": ("[[obstacles]]\nradius = 1.0\npath = 99\n", "path"),
    "s-obstacles-not-list.toml": ("obstacles = 3\n", "obstacles"),
    "s-syntax.toml": ("[[obstacles]\n", "cannot be parsed"),
    "s-yaml-list.yaml": ("- radius: 1\n", "the top level must be a table"),
    "s-nan-radius.toml": ("[[obstacles]]\nradius = nan\npath = 1\n", "radius"),
}

ARGUMENTS = [
    (["train", "--algo", "ddpg", "--set", "episodes=1e-3"], "episodes must be an integer"),
    (["train", "--algo", "ddpg", "--set", "hidden=[64, 'a']"], "hidden must be"),
    (["train", "--algo", "ddpg", "--set", "buffer_size=10**20"], "buffer_size"),
    (["train", "--algo", "ddpg", "--set", "=3"], "must look like key=value"),
    (["train", "--algo", "ddpg", "--seed", "-3"], "--seed"),
    (["train", "--algo", "ddpg", "--seed", "1.5"], "--seed"),
    (["train", "--algo", "ar-ddpg", "--alpha", "nan"], "alpha"),
    (["train", "--algo", "DDPG"], "unknown algorithm 'DDPG'"),
    (["train", "--algo", "ddpg", "--resume", "--out", "missing-run"], "no checkpoint"),
    (["fly", "--policy", "config.toml"], "config.toml"),
    (["fly", "--scenario", "unknown-key.toml"], "colour: unknown key"),
    (["fly", "--seed", "abc"], "--seed"),
    (["fly", "--episodes", "100000000"], "--episodes"),
    (["fly", "--out", "config.toml/sub"], "not a directory"),
    (["fly", "--policy", "pretrained:nope"], "unknown pretrained model 'nope' (available: "),
    (["fly", "--policy", "pretrained:DDPG"], "unknown pretrained model 'DDPG'"),
    (["models", "../ddpg"], "unknown pretrained model '../ddpg'"),
    (["export"], "--policy"),
    (["export", "--policy", "missing"], "agent directory 'missing' does not exist"),
    (["export", "--policy", "pretrained:ddpg", "--opset", "16"], "--opset: expected an opset"),
    (["export", "--policy", "pretrained:ddpg", "--out", "config.toml"], "not a directory"),
    (["export", "--policy", "pretrained:meta-adaptive"], "sampler is 'glr-klucb'"),
    (["evaluate", "--ensemble", "missing"], "missing"),
    (["evaluate", "--ensemble", "empty", "--attack", "teleport"], "unknown attack 'teleport'"),
    (["evaluate", "--ensemble", "empty", "--eps", "-1"], "--eps"),
    (["evaluate", "--ensemble", "empty", "--eps", "inf"], "--eps"),
    (["evaluate", "--ensemble", "empty", "--eps", "1", "2", "1"], "each budget once"),
    (["evaluate", "--ensemble", "empty", "--episodes", "0"], "--episodes"),
    (["evaluate", "--ensemble", "empty", "--scenario", "mars"], "unknown scenario 'mars'"),
    (["calibrate", "--ensemble", "empty", "--switch-every", "0"], "--switch-every"),
    (["calibrate", "--ensemble", "empty", "--sampler", "DTS"], "unknown sampler 'DTS'"),
    (["reproduce", "--preset", "smoke", "--set", "scenario=mars"], "unknown scenario 'mars'"),
    (["reproduce", "--preset", "smoke", "--eval-set", "eps=[-1.0]"], "eps"),
    (["reproduce", "--preset", "smoke", "--eval-set", "eps=[1.0, 1.0]"], "each budget once"),
    (["reproduce", "--preset", "smoke", "--eval-set", "scenario=mars"], "unknown scenario"),
    (["reproduce", "--preset", "smoke", "--eval-set", "gnss=['jam']"], "gnss"),
    (["reproduce", "--preset", "smoke", "--eval-set", "episodes"], "must look like key=value"),
    (
        ["reproduce", "--preset", "smoke", "--eval-set", "samplers=['dts', 'dts']"],
        "must name each sampler once",
    ),
    (
        ["reproduce", "--preset", "smoke", "--eval-set", "modes=['online', 'online']"],
        "once",
    ),
    (["reproduce", "--preset", "smoke", "--workers", "many"], "--workers"),
    (["reproduce", "--preset", "smoke", "--out", "config.toml"], "not a directory"),
    (["ensemble", "--set", "alphas=[]"], "alphas"),
    (["ensemble", "--set", "alphas=[0.2, 0.2]"], "distinct values"),
]


def _cases():
    for name, (_, message) in CONFIG_FILES.items():
        for command in (["train", "--algo", "ddpg"], ["ensemble"]):
            yield pytest.param(
                [*command, "--config", name], message, id=f"{command[0]} --config {name}"
            )
    for name, (_, message) in SCENARIO_FILES.items():
        yield pytest.param(["fly", "--scenario", name], message, id=f"fly --scenario {name}")
        yield pytest.param(
            ["train", "--algo", "ddpg", "--set", f"scenario='{name}'"],
            message,
            id=f"train scenario={name}",
        )
    for argv, message in ARGUMENTS:
        yield pytest.param(argv, message, id=" ".join(argv))


@pytest.fixture
def workdir(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for name, (content, _) in {**CONFIG_FILES, **SCENARIO_FILES}.items():
        data = content if isinstance(content, bytes) else content.encode()
        (tmp_path / name).write_bytes(data)
    (tmp_path / "config.toml").write_text("episodes = 3\n")
    (tmp_path / "empty").mkdir()
    return tmp_path


@pytest.mark.parametrize(("argv", "message"), list(_cases()))
def test_bad_input_exits_2_with_one_line_naming_it(argv, message, workdir, capsys):
    code = main(argv)
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert code == 2, (code, err)
    assert err.startswith("skyshield: error: "), err
    assert len(err.splitlines()) == 1, err
    assert message in err, err
    assert "Traceback" not in captured.err + captured.out
    assert not (workdir / "pwned").exists()


def test_bad_config_file_through_the_console_script(workdir):
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "skyshield.cli",
            "train",
            "--algo",
            "ddpg",
            "--config",
            "nested-table.toml",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 2
    assert done.stderr.count("\n") == 1 and "hidden must be" in done.stderr
    assert "Traceback" not in done.stderr


@pytest.mark.parametrize(
    ("error", "message"),
    [
        (MemoryError(), "out of memory"),
        (
            OSError(28, "No space left on device", "runs/x/episodes.csv"),
            "cannot access 'runs/x/episodes.csv': No space left on device",
        ),
        (
            PermissionError(13, "Permission denied", "runs/x"),
            "cannot access 'runs/x': Permission denied",
        ),
    ],
)
def test_memory_and_os_errors_are_one_line(error, message, workdir, capsys, monkeypatch):
    def fail(*args, **kwargs):
        raise error

    monkeypatch.setattr("skyshield.envs.scenarios.get_scenario", fail)
    assert main(["fly", "--out", "x"]) == 1  # a runtime failure, not a usage error
    err = capsys.readouterr().err.strip()
    assert err.startswith("skyshield: error: ") and message in err and len(err.splitlines()) == 1


def test_a_broken_pipe_stops_quietly(workdir, monkeypatch):
    def fail(*args, **kwargs):
        raise BrokenPipeError(32, "Broken pipe")

    monkeypatch.setattr("skyshield.envs.scenarios.get_scenario", fail)
    monkeypatch.setattr("os.dup2", lambda *args: None)  # keep pytest's stdout
    assert main(["fly", "--out", "x"]) == 141


def test_a_registered_sensor_attack_is_flown_by_fly(workdir, capsys, monkeypatch):
    from skyshield.attacks import SENSOR_ATTACKS, GNSSSpoofing

    made = []

    def factory(seed=0, **kwargs):
        made.append((seed, kwargs))
        return GNSSSpoofing("constant", seed=seed, **kwargs)

    monkeypatch.setitem(SENSOR_ATTACKS, "my-spoofer", (factory, "a test double"))
    assert main(["fly", "--attack", "my-spoofer", "--figures", "0", "--out", "x"]) == 0
    assert made == [(0, {})]
    assert main(["fly", "--attack", "my-spoofer", "--attack-onset", "5", "--out", "y"]) == 0
    assert made[-1] == (0, {"onset": 5})
