"""ONNX export: the actor graph's parity with torch, the meta-policy bundle and its
onnxruntime-only reference loop (examples/fly_onnx_bundle.py), the export command."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

from skyshield import pretrained  # noqa: E402
from skyshield.cli import main  # noqa: E402
from skyshield.envs.simulator import action_to_params  # noqa: E402
from skyshield.errors import ConfigError  # noqa: E402
from skyshield.export.actor import (  # noqa: E402
    actor_model,
    export_actor,
    parity,
    parity_observations,
)
from skyshield.export.bundle import BUNDLE_FILE, export_bundle  # noqa: E402
from skyshield.meta import build_meta_policy  # noqa: E402
from skyshield.rollout import rollout  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "examples" / "fly_onnx_bundle.py"
#: The export's parity bound on the IFDS parameters.
PARITY = 1e-5


@pytest.fixture(autouse=True)
def one_torch_thread():
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def tiny():
    """A DDPG reference and two AR-DDPG members with small untrained networks (16, 8) and
    their own normaliser statistics: another architecture than the shipped one, no training."""
    import torch

    from skyshield.agents import RunningNormalizer, TrainedAgent, make_spec
    from skyshield.config import PRESETS
    from skyshield.networks import Actor, Critic

    config = PRESETS["smoke"].replace(hidden=(16, 8))
    agents = []
    for k, (algorithm, alpha) in enumerate([("ddpg", None), ("ar-ddpg", 0.1), ("ar-ddpg", 0.3)]):
        torch.manual_seed(k)
        normalizer = RunningNormalizer(9)
        normalizer.update(np.random.default_rng(k).normal(2.0, 3.0, size=(64, 9)))
        adversary = Actor(9, 3, config.hidden) if alpha else None
        agents.append(
            TrainedAgent(
                make_spec(algorithm, 0, alpha),
                config,
                Actor(9, 3, config.hidden),
                adversary,
                Critic(9, 3, config.hidden),
                normalizer,
            )
        )
    return agents[0], agents[1:]


@pytest.fixture(scope="module")
def example():
    spec = importlib.util.spec_from_file_location("fly_onnx_bundle", EXAMPLE)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("name", ["ddpg", "ar-ddpg-alpha0.3", "pr-mdp"])
def test_exported_actor_matches_torch_on_10000_observations(name, tmp_path):
    agent = pretrained.load(name)
    path = export_actor(agent, tmp_path / "actor.onnx")
    obs = parity_observations(agent, 10_000, seed=1)
    # Some inputs beyond the normaliser's clip: the Clip node is exercised.
    z = np.abs((obs - agent.normalizer.mean) / agent.normalizer.std)
    assert (z > agent.normalizer.clip).any(axis=1).sum() > 10
    check = parity(agent, path, obs)
    assert check["observations"] == 10_000
    assert check["max_abs_diff_params"] <= PARITY
    assert check["max_abs_diff_action"] <= PARITY


def test_the_graph_maps_raw_observations_to_ifds_parameters(tmp_path):
    agent = pretrained.load("ddpg")
    model = actor_model(agent)
    assert model.opset_import[0].version >= 17
    assert [i.name for i in model.graph.input] == ["observation"]
    assert [o.name for o in model.graph.output] == ["params", "action"]
    ops = [n.op_type for n in model.graph.node]
    assert ops[:3] == ["Sub", "Div", "Clip"] and ops[-3:] == ["Tanh", "Mul", "Add"]
    path = tmp_path / "a.onnx"
    path.write_bytes(model.SerializeToString())
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    obs = np.random.default_rng(3).normal(size=(5, 9)).astype(np.float32) * 4
    params, action = session.run(None, {"observation": obs})
    assert params.shape == (5, 3) and ((params >= 0.1 - 1e-6) & (params <= 3.0 + 1e-6)).all()
    np.testing.assert_allclose(params, action_to_params(action), atol=1e-6)
    np.testing.assert_allclose(params, action_to_params(agent.predict(obs)), atol=PARITY)


def test_export_without_onnx_says_how_to_install_it(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "onnx", None)  # import onnx raises ImportError
    assert main(["export", "--policy", "pretrained:ddpg", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "pip install 'skyshield[export]'" in err and len(err.strip().splitlines()) == 1
    assert not list(tmp_path.iterdir())


def test_export_that_fails_its_parity_check_is_an_error(tmp_path, capsys, monkeypatch):
    import skyshield.export.actor as actor

    monkeypatch.setattr(
        actor,
        "parity",
        lambda agent, path: {
            "observations": 3,
            "max_abs_diff_params": 0.5,
            "max_abs_diff_action": 0.3,
        },
    )
    assert main(["export", "--policy", "pretrained:ddpg", "--out", str(tmp_path)]) == 2
    assert "do not deploy it" in capsys.readouterr().err


def test_export_refuses_an_opset_below_17():
    with pytest.raises(ConfigError, match="opset must be ≥ 17"):
        actor_model(pretrained.load("ddpg"), opset=16)


def test_bundle_flies_the_episodes_of_the_calibrated_meta_policy(tmp_path, example):
    meta = pretrained.load("meta-dts")
    export_bundle(meta, tmp_path / "bundle")
    seeds = [1_000_000 + k for k in range(3)]
    flown = example.fly(example.Bundle(tmp_path / "bundle"), "test", seeds)
    # The library's meta-policy on the same seeds, its actions recorded per step.
    recorder = _Recorder(meta)
    results, _ = rollout(recorder, "test", seeds)
    actions = np.stack(recorder.actions)  # (T, B, 3)
    arms = np.stack(recorder.arms)
    for k, (episode, result) in enumerate(zip(flown, results, strict=True)):
        assert episode["steps"] == result.steps
        assert episode["conflicts"] == result.conflicts
        assert episode["total_reward"] == pytest.approx(result.total_reward, abs=1e-4)
        np.testing.assert_array_equal(episode["arms"], arms[: result.steps, k])
        np.testing.assert_allclose(episode["actions"], actions[: result.steps, k], atol=1e-5)
    assert len({a for ep in flown for a in ep["arms"]}) > 1  # it does switch


def test_bundle_reproduces_decisions_for_another_ensemble_and_nonfinite_inputs(
    tiny, tmp_path, example
):
    """Another posterior and switching period, TS, and a NaN observation mid-flight: the
    reference loop holds the last action and its clock, as MetaPolicy does."""
    reference, members = tiny
    posterior = {
        "name": "ts",
        "num_arms": 3,
        "seed": 11,
        "params": {"a0": 1.0, "b0": 1.0},
        "stats": {"successes": [2.0, 1.0, 3.0], "failures": [1.0, 2.0, 1.5]},
        "t": 10,
    }
    meta = build_meta_policy(reference, members, posterior=posterior, switch_every=3)
    export_bundle(meta, tmp_path / "b")
    doc = json.loads((tmp_path / "b" / BUNDLE_FILE).read_text())
    assert doc["switch_every"] == 3 and [a["name"] for a in doc["arms"]] == meta.arm_names
    bundle = example.Bundle(tmp_path / "b")
    rng = np.random.default_rng(5)
    obs = rng.normal(size=(40, 2, 9)) * 3
    obs[7, 1] = np.nan
    meta.reset(2)
    uavs = [example.OnboardMetaPolicy(bundle, uav) for uav in range(2)]
    for t in range(40):
        expected = meta.predict(obs[t])
        got = np.stack([uav.act(obs[t, k])[1] for k, uav in enumerate(uavs)])
        np.testing.assert_allclose(got, expected, atol=1e-5)
    assert uavs[1].clock == 39 and meta.clock[1] == 39


def test_bundle_refuses_samplers_it_does_not_carry(tiny, tmp_path):
    reference, members = tiny
    meta = build_meta_policy(reference, members, sampler_name="ucb")
    with pytest.raises(ConfigError, match="Beta posterior"):
        export_bundle(meta, tmp_path / "b")


def test_bundle_detects_a_swapped_member_file(tmp_path, example, tiny):
    reference, members = tiny
    export_bundle(build_meta_policy(reference, members), tmp_path / "b")
    files = sorted((tmp_path / "b" / "members").iterdir())
    files[0].write_bytes(files[1].read_bytes())
    with pytest.raises(ValueError, match=r"does not match bundle\.json"):
        example.Bundle(tmp_path / "b")


def test_export_command_writes_a_checked_model_and_a_bundle(tmp_path, capsys):
    assert main(["export", "--policy", "pretrained:nr-mdp", "--out", str(tmp_path / "a")]) == 0
    out = capsys.readouterr().out
    assert (tmp_path / "a" / "nr-mdp-alpha0.1.onnx").is_file()
    assert "onnxruntime vs torch on 10000 observations" in out
    diff = float(out.split("max |Δ params| ")[1].split(",")[0])
    assert diff <= PARITY
    assert main(["export", "--policy", "pretrained:meta-dts-online", "--out", str(tmp_path)]) == 0
    captured = capsys.readouterr()
    assert "calibrated mode" in captured.err  # an online meta-policy is exported calibrated
    assert (tmp_path / BUNDLE_FILE).is_file() and len(list(tmp_path.glob("members/*.onnx"))) == 6


def test_export_of_the_adaptive_meta_policy_is_refused_in_one_line(tmp_path, capsys):
    argv = ["export", "--policy", "pretrained:meta-adaptive", "--out", str(tmp_path)]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("skyshield: error: ") and "glr-klucb" in err


@pytest.mark.parametrize("shield", [False, True])
def test_example_runs_without_importing_torch(tmp_path, shield):
    export_bundle(pretrained.load("meta-dts"), tmp_path / "bundle")
    argv = [sys.executable, str(EXAMPLE), str(tmp_path / "bundle"), "--episodes", "1"]
    run = subprocess.run(
        [*argv, *(["--shield"] if shield else [])],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert run.returncode == 0, run.stderr
    assert "torch imported: False" in run.stdout
    assert len([line for line in run.stdout.splitlines() if line.split()[0].isdigit()]) == 1


def test_the_shielded_example_flies_as_the_shielded_meta_policy(tmp_path, example):
    from skyshield.safety import ShieldedPolicy

    export_bundle(pretrained.load("meta-dts"), tmp_path / "bundle")
    seeds = [1_000_001]
    flown = example.fly_shielded(example.Bundle(tmp_path / "bundle"), "test", seeds)
    shielded = ShieldedPolicy(pretrained.load("meta-dts"))
    results, _ = rollout(shielded, "test", seeds)
    expected = shielded.episode_stats()["interventions"]
    for episode, result, n in zip(flown, results, expected, strict=True):
        assert episode["total_reward"] == pytest.approx(result.total_reward, abs=1e-4)
        assert (episode["steps"], episode["interventions"]) == (result.steps, n)


class _Recorder:
    """``policy`` with each step's actions and acting arms recorded."""

    def __init__(self, policy) -> None:
        self.policy, self.actions, self.arms = policy, [], []

    def reset(self, num_envs: int) -> None:
        self.policy.reset(num_envs)

    def predict(self, obs, deterministic: bool = True):
        self.arms.append(self.policy.next_arms(obs))
        action = self.policy.predict(obs)
        self.actions.append(action)
        return action
