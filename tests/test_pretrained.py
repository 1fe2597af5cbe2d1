"""The pretrained models shipped as package data: catalogue, loader, CLI, budget, provenance."""

from __future__ import annotations

import csv
import gzip
import json
from pathlib import Path

import numpy as np
import pytest

from skyshield import pretrained
from skyshield.agents import TrainedAgent
from skyshield.cli import main
from skyshield.errors import CheckpointError, ConfigError
from skyshield.meta import MetaPolicy
from skyshield.rollout import rollout

REPO = Path(__file__).resolve().parents[1]
AGENTS = [
    "ddpg",
    *(f"ar-ddpg-alpha{a}" for a in ("0.1", "0.2", "0.3", "0.4", "0.5")),
    "pr-mdp",
    "nr-mdp",
    "adv-ddpg",
]
METAS = ["meta-dts", "meta-dts-online", "meta-adaptive"]
#: The package data budget of the shipped models.
BUDGET_BYTES = 5 * 1024 * 1024


@pytest.fixture(autouse=True)
def one_torch_thread():
    """Small-batch forwards, as the CLI runs them (a second thread only contends)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_catalogue_lists_every_shipped_model_with_its_figures():
    models = {m.name: m for m in pretrained.list_models()}
    assert set(models) == set(AGENTS) | set(METAS)
    for name in AGENTS:
        assert models[name].kind == "agent"
    for name in METAS:
        assert models[name].kind == "meta-policy"
    for model in models.values():
        manifest = model.manifest
        training = manifest["training"]
        assert len(training["trained_at"]["commit"]) == 40
        assert set(training["versions"]) == {"skyshield", "python", "numpy", "torch"}
        assert model.figures().count("%") == 3  # three headline cells


def test_agent_manifests_record_config_and_this_seeds_evaluation():
    model = pretrained.info("ddpg")
    training = model.manifest["training"]
    assert training["algorithm"] == "ddpg" and training["training_seed"] == 0
    assert training["config"]["episodes"] == 200  # the paper preset
    cells = model.manifest["evaluation"]["this_model"]
    assert len(cells) == 14  # clean, PGD 5 ε × 2 threat models, 3 GNSS cells
    assert all(c["episodes"] == 100 and c["training_seeds"] == 1 for c in cells)
    three = model.manifest["evaluation"]["three_training_seeds"]
    assert all(c["training_seeds"] == 3 and c["episodes"] == 300 for c in three)


def test_package_data_fits_the_budget():
    total = sum(p.stat().st_size for p in pretrained.ROOT.rglob("*") if p.is_file())
    assert total <= BUDGET_BYTES
    assert not list(pretrained.ROOT.rglob("*.pt")) and not list(pretrained.ROOT.rglob("*.pkl"))


@pytest.mark.parametrize("name", AGENTS)
def test_agents_load_through_the_normal_loader(name):
    agent = pretrained.load(name)
    assert isinstance(agent, TrainedAgent)
    assert agent.spec.algorithm == pretrained.info(name).manifest["training"]["algorithm"]
    # The same checkpoint, read directly, acts identically.
    direct = TrainedAgent.load(pretrained.info(name).directory)
    obs = np.random.default_rng(0).normal(size=(16, 9)) * 3
    np.testing.assert_array_equal(agent.predict(obs), direct.predict(obs))


def test_shipped_weights_are_the_committed_runs():
    source = REPO / "models" / "paper-3seeds" / "seed0"
    if not source.is_dir():
        pytest.skip("models/paper-3seeds is not in this checkout")
    for name in AGENTS:
        model = pretrained.info(name)
        shipped = json.loads((model.directory / "agent.json").read_text())
        original = REPO / model.manifest["training"]["source"] / "agent.json"
        assert shipped == json.loads(original.read_text())
        tensor = model.directory / shipped["tensors_file"]
        assert tensor.read_bytes() == (original.parent / shipped["tensors_file"]).read_bytes()


def test_meta_policies_are_built_in_their_mode():
    meta = pretrained.load("meta-dts")
    assert isinstance(meta, MetaPolicy)
    assert (meta.mode, meta.sampler.name, meta.switch_every) == ("calibrated", "dts", 10)
    assert meta.arm_names == [
        "ddpg-seed0",
        *(f"ar-ddpg-alpha{a}-seed0" for a in ("0.1", "0.2", "0.3", "0.4", "0.5")),
    ]
    calibration = json.loads((pretrained.ROOT / "calibration" / "calibration.json").read_text())
    assert meta.sampler.state()["stats"] == calibration["posteriors"]["dts"]["stats"]
    assert pretrained.load("meta-dts-online").mode == "online"
    adaptive = pretrained.load("meta-adaptive")
    assert adaptive.mode == "adaptive" and adaptive.conditions is not None


def _evaluation_rows(method: str, count: int) -> list[float]:
    path = REPO / "docs" / "results" / "paper-3seeds" / "results" / "episodes.csv.gz"
    if not path.is_file():
        pytest.skip("docs/results/paper-3seeds is not in this checkout")
    with gzip.open(path, "rt", newline="") as handle:
        rows = [
            r
            for r in csv.DictReader(handle)
            if r["method"] == method and r["training_seed"] == "0" and r["attack"] == "none"
        ]
    return [float(r["total_reward"]) for r in rows[:count]]


@pytest.mark.parametrize(
    ("name", "label"), [("ddpg", "DDPG"), ("meta-dts", "meta DTS (calibrated)")]
)
def test_shipped_models_fly_the_episodes_their_figures_come_from(name, label):
    """The first clean test episodes of the committed evaluation, flown again (its episodes
    are seeds 1000000…; a calibrated meta-policy's env k is episode k in both)."""
    expected = _evaluation_rows(label, 4)
    results, _ = rollout(pretrained.load(name), "test", range(1_000_000, 1_000_004))
    np.testing.assert_allclose([r.total_reward for r in results], expected, atol=1e-4)


def test_unknown_names_list_the_available_ones():
    with pytest.raises(ConfigError, match=r"available: .*meta-dts"):
        pretrained.load("ddpg-seed7")
    with pytest.raises(ConfigError, match="unknown pretrained model"):
        pretrained.info("../ddpg")


def test_a_corrupted_manifest_is_a_checkpoint_error(tmp_path, monkeypatch):
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "manifest.json").write_text("{not json")
    monkeypatch.setattr(pretrained, "ROOT", tmp_path)
    with pytest.raises(CheckpointError, match="not valid JSON"):
        pretrained.list_models()


# ------------------------------------------------------------------------- CLI
def test_models_command_prints_one_line_per_model(capsys):
    assert main(["models"]) == 0
    out = capsys.readouterr().out
    lines = [line.split() for line in out.splitlines() if line.startswith("  ")]
    assert {line[0] for line in lines} == set(AGENTS) | set(METAS)
    assert all("clean" in " ".join(line) or "campaign" in " ".join(line) for line in lines)


def test_models_command_describes_one_model(capsys):
    assert main(["models", "pr-mdp"]) == 0
    out = capsys.readouterr().out
    assert "trained at commit" in out and "gnss-zone" in out and "pgd ε=2.5 white-box" in out


def test_fly_a_pretrained_meta_policy_behind_the_shield(tmp_path, capsys):
    out = tmp_path / "fly"
    argv = ["fly", "--policy", "pretrained:meta-dts", "--scenario", "test", "--episodes", "1"]
    assert main([*argv, "--figures", "0", "--shield", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "MetaPolicy(dts, calibrated" in text and "shield" in text
    with (out / "episodes.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == 1 and "interventions" in rows[0]


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["fly", "--policy", "pretrained:nope"], "unknown pretrained model 'nope' (available: "),
        (["models", "nope"], "unknown pretrained model 'nope'"),
        (["export", "--policy", "pretrained:"], "unknown pretrained model ''"),
    ],
)
def test_bad_pretrained_names_exit_2_with_one_line(argv, message, capsys, tmp_path):
    assert main([*argv, *(["--out", str(tmp_path / "o")] if argv[0] != "models" else [])]) == 2
    err = capsys.readouterr().err
    assert err.startswith("skyshield: error: ") and message in err
    assert len(err.strip().splitlines()) == 1
