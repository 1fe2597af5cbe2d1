"""Pretrained models shipped with the package: fly a learned policy without training one.

The committed three-seed paper run (``models/paper-3seeds``, docs/results/paper-3seeds)
ships its training seed 0 as package data, one directory per model::

    ddpg/                   manifest.json, agent.json, agent-<hash>.safetensors
    ar-ddpg-alpha0.1/ … ar-ddpg-alpha0.5/       the ensemble's members (ΔH kept all five)
    pr-mdp/  nr-mdp/  adv-ddpg/                 the baselines
    meta-dts/               manifest.json: the meta-policy over ddpg and the five members,
                            calibrated DTS (the paper)
    meta-dts-online/        the same posterior in online mode
    meta-adaptive/          the adaptive mode with the calibrated condition table
    calibration/            calibration.json (every sampler's posterior), conditions.json

An agent's directory is an ordinary checkpoint (:meth:`TrainedAgent.load` reads it, hash
check included); a meta-policy's manifest names its arms (other pretrained names), its mode,
sampler and settings. Each ``manifest.json`` records the training run (source, commit,
package versions, training config) and the model's evaluation figures.

::

    from skyshield import pretrained
    pretrained.list_models()            # [PretrainedModel('ddpg', …), …]
    policy = pretrained.load("meta-dts")
    skyshield fly --policy pretrained:meta-dts --episodes 5     # the same, on the CLI
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from skyshield._version import __version__
from skyshield.errors import CheckpointError, ConfigError

ROOT = Path(__file__).resolve().parent
MANIFEST = "manifest.json"
MANIFEST_FORMAT = "skyshield-pretrained"
MANIFEST_VERSION = 1
CALIBRATION_DIR = "calibration"
#: ``--policy pretrained:NAME`` on the command line.
PREFIX = "pretrained:"


@dataclass(frozen=True)
class PretrainedModel:
    """One shipped model: its name, kind (``agent`` or ``meta-policy``) and manifest."""

    name: str
    kind: str
    description: str
    directory: Path
    manifest: dict[str, Any] = field(repr=False, compare=False)

    @property
    def label(self) -> str:
        """How the evaluation tables name it (``DDPG``, ``meta DTS (calibrated)``, …)."""
        return str(self.manifest.get("evaluation", {}).get("label", self.name))

    def figures(self) -> str:
        """One line of its evaluation figures: mean reward / conflict-free rate per headline
        cell (training seed 0, the shipped weights)."""
        cells = self.manifest.get("evaluation", {}).get("headline", [])
        return ", ".join(
            f"{c['cell']} {c['total_reward']:.1f} / {100 * c['conflict_free']:.0f}%" for c in cells
        )


def list_models() -> list[PretrainedModel]:
    """Every shipped model, agents first, in name order."""
    models = []
    for path in sorted(ROOT.glob(f"*/{MANIFEST}")):
        models.append(_model(path))
    return sorted(models, key=lambda m: (m.kind != "agent", m.name))


def names() -> list[str]:
    return [m.name for m in list_models()]


def manifest_header() -> dict[str, Any]:
    """The keys a manifest starts with (as every SkyShield JSON document)."""
    return {
        "format": MANIFEST_FORMAT,
        "format_version": MANIFEST_VERSION,
        "library_version": __version__,
    }


def _model(path: Path) -> PretrainedModel:
    # Read with json alone: listing the models must not import torch (seconds).
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"'{path}' is not valid JSON ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != MANIFEST_FORMAT:
        raise CheckpointError(f"'{path}' is not a {MANIFEST_FORMAT} file")
    if doc.get("format_version") != MANIFEST_VERSION:
        raise CheckpointError(
            f"'{path}' has format version {doc.get('format_version')!r}; this SkyShield reads "
            f"version {MANIFEST_VERSION}"
        )
    try:
        return PretrainedModel(
            str(doc["name"]), str(doc["kind"]), str(doc["description"]), path.parent, doc
        )
    except KeyError as exc:
        raise CheckpointError(f"'{path}': bad manifest (missing {exc})") from None


def info(name: str) -> PretrainedModel:
    """The model called ``name`` (ConfigError listing the names if there is none)."""
    path = ROOT / str(name) / MANIFEST
    if "/" in str(name) or "\\" in str(name) or not path.is_file():
        raise ConfigError(f"unknown pretrained model {name!r} (available: {', '.join(names())})")
    return _model(path)


def load(name: str):
    """The shipped model ``name``: a :class:`~skyshield.agents.TrainedAgent` or a
    :class:`~skyshield.meta.MetaPolicy` (ConfigError for an unknown name)."""
    model = info(name)
    if model.kind == "agent":
        from skyshield.agents.policy import TrainedAgent

        return TrainedAgent.load(model.directory)
    if model.kind == "meta-policy":
        return _meta_policy(model)
    raise CheckpointError(f"'{model.directory / MANIFEST}': unknown kind {model.kind!r}")


def _meta_policy(model: PretrainedModel):
    from skyshield.agents.policy import TrainedAgent
    from skyshield.meta.conditions import ConditionTable
    from skyshield.meta.policy import MetaPolicy
    from skyshield.meta.registry import make_sampler, sampler_from_state

    doc = model.manifest
    where = model.directory / MANIFEST
    try:
        arms = [TrainedAgent.load(info(arm).directory) for arm in doc["arms"]]
        settings = dict(doc["settings"])
        mode, sampler_name = str(doc["mode"]), str(doc["sampler"])
        conditions = None
        if mode == "adaptive":
            conditions = ConditionTable.load((ROOT / doc["conditions"]).parent)
            sampler = make_sampler(sampler_name, len(arms), seed=int(settings["seed"]))
        else:
            calibration = json.loads((ROOT / doc["calibration"]).read_text(encoding="utf-8"))
            sampler = sampler_from_state(calibration["posteriors"][sampler_name])
        return MetaPolicy(
            arms[0],
            arms[1:],
            sampler,
            mode,
            switch_every=int(settings["switch_every"]),
            window=int(settings["window"]),
            eps=float(settings["eps"]),
            fw_steps=int(settings["fw_steps"]),
            seed=int(settings["seed"]),
            conditions=conditions,
        )
    except (KeyError, TypeError, ValueError, OSError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"'{where}': bad pretrained meta-policy ({exc})") from None


def is_pretrained(spec: str | Path) -> bool:
    """Whether a ``--policy`` value names a shipped model (``pretrained:NAME``)."""
    return str(spec).startswith(PREFIX)


def load_policy(spec: str | Path):
    """``pretrained:NAME`` (a shipped model) or a directory (a trained agent or a saved
    meta-policy, :func:`skyshield.meta.load_policy`)."""
    if is_pretrained(spec):
        return load(str(spec)[len(PREFIX) :])
    from skyshield.meta.policy import load_policy as load_directory

    return load_directory(Path(spec))


__all__ = [
    "PREFIX",
    "PretrainedModel",
    "info",
    "is_pretrained",
    "list_models",
    "load",
    "load_policy",
    "manifest_header",
    "names",
]
