"""Agent files: round trip, and every way a file can be wrong gives a clear CheckpointError."""

import json
import pickle
import shutil

import numpy as np
import pytest
import torch

from skyshield.agents.algorithms import make_spec
from skyshield.agents.policy import AGENT_FORMAT, TrainedAgent
from skyshield.agents.population import Population
from skyshield.agents.trainer import STATE_FORMAT, Callback, train
from skyshield.config import PRESETS
from skyshield.errors import CheckpointError
from skyshield.testing import tensor_file


@pytest.fixture(scope="module")
def agent_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("agent")
    config = PRESETS["smoke"].replace(episodes=6, exploration_episodes=5)
    train([make_spec("ar-ddpg", 0, 0.2)], config, [root / "run"])
    return root / "run"


@pytest.fixture
def copy(agent_dir, tmp_path):
    target = tmp_path / "agent"
    shutil.copytree(agent_dir, target)
    return target


def test_round_trip_predicts_identically_and_keeps_metadata(agent_dir, tmp_path):
    agent = TrainedAgent.load(agent_dir)
    agent.save(tmp_path / "again")
    again = TrainedAgent.load(tmp_path / "again")
    obs = np.random.default_rng(3).normal(size=(16, 9)) * 5
    assert np.array_equal(agent.predict(obs), again.predict(obs))
    assert again.spec == agent.spec and again.config == agent.config
    assert again.progress["updates"] == agent.progress["updates"] > 0
    assert agent.predict(obs[0]).shape == (3,)
    meta = json.loads((agent_dir / "agent.json").read_text())
    for key in ("library_version", "format_version", "spec", "config", "normalizer"):
        assert key in meta


def test_nan_observation_is_a_clear_error(agent_dir):
    with pytest.raises(ValueError, match="NaN or inf"):
        TrainedAgent.load(agent_dir).predict(np.full(9, np.nan))


def _break(path, how):
    data = path.read_bytes()
    if how == "truncate":
        path.write_bytes(data[: len(data) // 2])
    elif how == "bitflip":
        i = len(data) - 100
        path.write_bytes(data[:i] + bytes([data[i] ^ 0x10]) + data[i + 1 :])
    elif how == "delete":
        path.unlink()


@pytest.mark.parametrize("how", ["truncate", "bitflip", "delete"])
def test_damaged_tensor_file_is_rejected(copy, how):
    _break(tensor_file(copy / "agent", AGENT_FORMAT), how)
    with pytest.raises(CheckpointError, match=r"agent-[0-9a-f]{16}\.safetensors"):
        TrainedAgent.load(copy)


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda m: m.update(format_version=99), "format version 99"),
        (lambda m: m.update(format="something-else"), "not a skyshield-agent"),
        (lambda m: m["config"].update(hidden=[32, 32]), "shape"),
        (lambda m: m["config"].update(gamma="high"), "gamma"),
        (lambda m: m["spec"].update(algorithm="sac"), "unknown algorithm"),
        (lambda m: m["normalizer"].update(var=[-1.0] * 9), "normaliser"),
        (lambda m: m.pop("spec"), "spec"),
        (lambda m: m.update(tensors_file="../agent.safetensors"), "invalid tensor file"),
        (lambda m: m.update(tensors_file="/etc/passwd"), "invalid tensor file"),
    ],
)
def test_mismatched_metadata_is_rejected(copy, edit, message):
    meta = json.loads((copy / "agent.json").read_text())
    edit(meta)
    (copy / "agent.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match=message):
        TrainedAgent.load(copy)


def test_truncated_json_and_foreign_files_are_rejected(copy, tmp_path):
    text = (copy / "agent.json").read_text()
    (copy / "agent.json").write_text(text[: len(text) // 2])
    with pytest.raises(CheckpointError, match="not valid JSON"):
        TrainedAgent.load(copy)
    with pytest.raises(CheckpointError, match="does not exist"):
        TrainedAgent.load(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(CheckpointError, match="no checkpoint"):
        TrainedAgent.load(tmp_path / "empty")


class _Payload:
    def __reduce__(self):  # unpickling this would create a file
        return (open, ("/tmp/skyshield-pickle-ran", "w"))


def test_a_pickle_named_like_a_checkpoint_is_never_unpickled(copy, tmp_path):
    import hashlib

    marker = __import__("pathlib").Path("/tmp/skyshield-pickle-ran")
    marker.unlink(missing_ok=True)
    blob = pickle.dumps({"actor.net.0.weight": _Payload()})
    tensor_file(copy / "agent", AGENT_FORMAT).write_bytes(blob)
    meta = json.loads((copy / "agent.json").read_text())
    meta["tensors_sha256"] = hashlib.sha256(blob).hexdigest()  # even with a matching hash
    (copy / "agent.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="cannot be read"):
        TrainedAgent.load(copy)
    assert not marker.exists()


def test_resume_from_a_damaged_checkpoint_is_rejected(tmp_path):
    config = PRESETS["smoke"].replace(episodes=6)
    spec = make_spec("ddpg", 0)
    train([spec], config, [tmp_path / "run"])
    (tmp_path / "run" / "agent.json").unlink()
    _break(tensor_file(tmp_path / "run" / "checkpoint" / "state", STATE_FORMAT), "bitflip")
    with pytest.raises(CheckpointError, match="does not match"):
        train([spec], config, [tmp_path / "run"], resume=True)


def test_weights_are_only_read_with_safetensors(agent_dir, tmp_path, monkeypatch):
    import torch

    from skyshield.meta import MetaPolicy, build_meta_policy

    agent = TrainedAgent.load(agent_dir)
    build_meta_policy(agent, [agent]).save(tmp_path / "meta")

    def forbidden(*args, **kwargs):
        raise AssertionError("a pickle-based loader was called")

    for module, name in (
        (torch, "load"),
        (pickle, "load"),
        (pickle, "loads"),
        (pickle, "Unpickler"),
        (np, "load"),
    ):
        monkeypatch.setattr(module, name, forbidden)
    TrainedAgent.load(agent_dir)
    MetaPolicy.load(tmp_path / "meta")
    config = PRESETS["smoke"].replace(episodes=6)
    spec = make_spec("ddpg", 0)
    with pytest.raises(KeyboardInterrupt):
        train([spec], config, [tmp_path / "run"], callbacks=[_StopAfter(2)])
    (result,) = train([spec], config, [tmp_path / "run"], resume=True)  # reads the checkpoint
    assert len(result.episodes) == 6


class _StopAfter(Callback):
    def __init__(self, episodes):
        self.episodes = episodes

    def on_checkpoint(self, completed, members):
        if completed.min() >= self.episodes:
            raise KeyboardInterrupt


def test_member_state_round_trips_and_refuses_an_old_noise_stream_only_where_it_matters():
    config = PRESETS["smoke"]
    pop = Population([make_spec("ar-ddpg", 0, 0.1), make_spec("ddpg", 1)], config)
    tensors, meta = pop.member_state(0)
    expected = torch.randn(5, generator=pop.noise_generators[0].clone_state())
    pop.noise_generators[0].manual_seed(123)
    with torch.no_grad():
        pop.actor.params[0][0].add_(1.0)
        pop.critic_opt.exp_avg[0][0].add_(1.0)
    pop.load_member_state(0, tensors, meta, "test")
    assert torch.equal(torch.randn(5, generator=pop.noise_generators[0]), expected)
    assert torch.equal(pop.actor.params[0][0], tensors["actor.0"])
    assert torch.equal(
        pop.optimizer_tensors()["critic_opt.exp_avg.0"][0], tensors["critic_opt.exp_avg.0"]
    )
    # Written while the SGLD noise came from NumPy: no noise generator state. The AR-DDPG
    # member (ψ > 0) cannot continue its stream; the DDPG member (ψ = 0) has none to continue.
    old = {k: v for k, v in tensors.items() if k != "rng.noise"}
    with pytest.raises(CheckpointError, match="older SkyShield"):
        pop.load_member_state(0, old, meta, "test")
    tensors, meta = pop.member_state(1)
    pop.load_member_state(1, {k: v for k, v in tensors.items() if k != "rng.noise"}, meta, "t")
    del meta["rngs"]["sample"]
    with pytest.raises(CheckpointError, match="inconsistent"):
        pop.load_member_state(1, tensors, meta, "test")
