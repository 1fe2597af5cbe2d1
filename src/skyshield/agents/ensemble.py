"""The ensemble builder (Algorithm 1): AR-DDPG members over α, kept by the entropy gap ΔH.

**How ΔH is estimated** (the paper gives ``ΔH = E[H^rand_α − max H^opt_α]`` only):

* the data are episodic training rewards (the total reward of each training episode);
* ``H^rand`` is the differential entropy of the rewards of the exploration episodes (uniform
  random actions, before any update), estimated by :func:`scipy.stats.differential_entropy`
  with its default method (``auto``: a spacing estimator, Ebrahimi's for 11–1000 samples, so
  at the paper's 30 episodes, and Van Es's for 10 or fewer);
* ``H^opt`` is the same estimate over the **last** ``entropy_window`` exploitation episodes:
  the converged part of training. The paper's ``max`` over exploitation blocks would include
  the learning transient (the first blocks, where the policy still changes fast and the
  rewards spread the most), so on short runs every ΔH came out negative and nothing was kept;
  the last block is the policy the ensemble deploys;
* ``E`` averages over training seeds.

:func:`load_kept_members` is the one place that decides what an ensemble deploys: the kept
members or, when none passed, all trained members with a warning (used by ``calibrate``,
``evaluate`` and ``reproduce`` alike).

A member is kept while ``ΔH > H_th`` (``entropy_threshold``): the α sweep stops at the first α
that fails, as in Algorithm 1, even if a later α would pass. When the members are trained
together all α are trained, and the same rule is applied afterwards (a sequential build stops
training at the first failure instead). The DDPG reference (α = 0) is trained with the
ensemble: the value-shift estimates of the meta-policy (eqs 15–18) need its critic.

The ensemble directory::

    manifest.json          members, α, seeds, ΔH per α, kept or not, reference member
    ddpg-seed0/ …          one run directory per member and seed (see trainer)
    ar-ddpg-alpha0.1-seed0/
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.stats import differential_entropy

from skyshield.agents.algorithms import make_spec
from skyshield.agents.checkpoint import document_header, read_document
from skyshield.agents.policy import TrainedAgent
from skyshield.agents.trainer import Callback, TrainResult, train
from skyshield.config import TrainConfig
from skyshield.errors import CheckpointError
from skyshield.io import atomic_write_text

MANIFEST = "manifest.json"
MANIFEST_FORMAT = "skyshield-ensemble"
#: Fewer episodes than this in a phase give no entropy estimate (ΔH is then NaN).
MIN_ENTROPY_SAMPLES = 5  # scipy.stats.differential_entropy's default window needs ≥ 5


def reward_entropy(rewards: Sequence[float] | np.ndarray) -> float:
    """Differential entropy (nats) of episodic rewards; NaN if too few or all equal."""
    values = np.asarray(rewards, dtype=np.float64)
    if values.size < MIN_ENTROPY_SAMPLES or np.ptp(values) == 0.0:
        return math.nan
    return float(differential_entropy(values))


def entropy_gap(
    exploration: Sequence[float] | np.ndarray,
    exploitation: Sequence[float] | np.ndarray,
    window: int,
) -> float:
    """``H^rand − H^opt(last window)`` for one training run (see the module docstring);
    NaN with fewer than ``window`` exploitation episodes."""
    h_rand = reward_entropy(exploration)
    values = np.asarray(exploitation, dtype=np.float64)
    if values.size < window:
        return math.nan
    h_opt = reward_entropy(values[-window:])
    if not (math.isfinite(h_rand) and math.isfinite(h_opt)):
        return math.nan
    return h_rand - h_opt


@dataclass
class EnsembleMember:
    """One trained agent of the ensemble directory."""

    name: str
    algorithm: str
    alpha: float
    seed: int
    directory: str
    delta_h: float | None
    kept: bool


def ensemble_specs(config: TrainConfig, seeds: Sequence[int]):
    """DDPG plus one AR-DDPG per α, for each seed, with their directory names."""
    specs = []
    for seed in seeds:
        specs.append(make_spec("ddpg", seed, name=f"ddpg-seed{seed}"))
        specs += [
            make_spec("ar-ddpg", seed, alpha, name=f"ar-ddpg-alpha{alpha:g}-seed{seed}")
            for alpha in config.alphas
        ]
    return specs


def build_ensemble(
    config: TrainConfig,
    seeds: Sequence[int],
    out: str | Path,
    *,
    together: bool = True,
    resume: bool = False,
    progress: bool = False,
    callbacks: Sequence[Callback] = (),
) -> dict[str, Any]:
    """Train the DDPG reference and the AR-DDPG members, apply the ΔH rule, write the
    manifest; returns it. ``together`` trains all members in one population, otherwise one
    α after another (stopping at the first α with ``ΔH ≤ H_th``)."""
    out = Path(out)
    seeds = [int(s) for s in seeds]
    specs = ensemble_specs(config, seeds)
    dirs = [out / s.name for s in specs]
    results: dict[str, TrainResult] = {}
    if together:
        for spec, result in zip(
            specs,
            train(specs, config, dirs, resume=resume, progress=progress, callbacks=callbacks),
            strict=True,
        ):
            results[spec.name] = result
    else:
        by_alpha: dict[float, list[int]] = {}
        for i, spec in enumerate(specs):
            by_alpha.setdefault(spec.alpha, []).append(i)
        for alpha in sorted(by_alpha):
            chosen = by_alpha[alpha]
            batch = train(
                [specs[i] for i in chosen],
                config,
                [dirs[i] for i in chosen],
                resume=resume and all((dirs[i] / "checkpoint").exists() for i in chosen),
                progress=progress,
                callbacks=callbacks,
            )
            results.update({r.spec.name: r for r in batch})
            if alpha > 0 and not passes(_gap(batch, config), config.entropy_threshold):
                break
    manifest = _manifest(config, seeds, specs, results, out)
    atomic_write_text(out / MANIFEST, json.dumps(manifest, indent=2, allow_nan=False) + "\n")
    return manifest


def _gap(results: Sequence[TrainResult], config: TrainConfig) -> float | None:
    gaps = [
        entropy_gap(r.exploration_rewards, r.exploitation_rewards, config.entropy_window)
        for r in results
    ]
    gaps = [g for g in gaps if math.isfinite(g)]
    return float(np.mean(gaps)) if gaps else None


def passes(gap: float | None, threshold: float) -> bool:
    """The ΔH rule for one α: kept when ``ΔH > H_th``; an undefined ΔH (too few episodes)
    keeps the member."""
    return gap is None or gap > threshold


def keep_rule(
    gaps: dict[float, float | None], alphas: Sequence[float], threshold: float
) -> dict[float, bool]:
    """Algorithm 1's rule: walking up the α sweep, keep members while ``ΔH > H_th``; the
    first α that fails (or was not trained) ends the ensemble. ``None`` ΔH keeps."""
    kept, still = {}, True
    for alpha in sorted(alphas):
        gap = gaps.get(alpha, math.nan)
        still = still and alpha in gaps and passes(gap, threshold)
        kept[alpha] = still
    return kept


def _manifest(config, seeds, specs, results, out) -> dict[str, Any]:
    alphas = [0.0, *config.alphas]
    gaps = {}
    for alpha in alphas:
        members = [r for r in results.values() if r.spec.alpha == alpha]
        gaps[alpha] = _gap(members, config) if members else None
    trained = {r.spec.alpha for r in results.values()}
    kept = {
        0.0: True,
        **keep_rule(
            {a: gaps[a] for a in config.alphas if a in trained},
            config.alphas,
            config.entropy_threshold,
        ),
    }
    members = [
        EnsembleMember(
            s.name,
            s.algorithm,
            s.alpha,
            s.seed,
            s.name,
            gaps.get(s.alpha),
            kept.get(s.alpha, False),
        ).__dict__
        for s in specs
        if s.name in results
    ]
    return {
        **document_header(MANIFEST_FORMAT),
        "seeds": seeds,
        "reference": "ddpg",
        "entropy_threshold": config.entropy_threshold,
        "entropy_window": config.entropy_window,
        "delta_h": [
            {
                "alpha": a,
                "delta_h": gaps[a],
                "kept": kept.get(a, False),
                "trained": gaps[a] is not None or any(r.spec.alpha == a for r in results.values()),
            }
            for a in alphas
        ],
        "members": members,
        "config": config.to_dict(),
    }


def load_manifest(directory: str | Path) -> dict[str, Any]:
    """Read ``manifest.json`` of an ensemble directory (CheckpointError if it is not one)."""
    path = Path(directory) / MANIFEST
    if not path.is_file():
        raise CheckpointError(f"'{directory}' is not an ensemble directory (no {MANIFEST})")
    manifest = read_document(path, MANIFEST_FORMAT)
    return manifest


def load_kept_members(
    directory: str | Path, seed: int | None = None
) -> tuple[TrainedAgent, list[TrainedAgent], str | None]:
    """``(reference, members, warning)``: the kept AR-DDPG members, or every trained member
    and a warning saying so when none passed the ΔH rule (``warning`` is None otherwise)."""
    manifest = load_manifest(directory)
    seed = manifest["seeds"][0] if seed is None else seed
    rows = [m for m in manifest["members"] if m["seed"] == seed and m["algorithm"] == "ar-ddpg"]
    if any(m["kept"] for m in rows):
        return (*load_ensemble(directory, seed=seed), None)
    reference, members = load_ensemble(directory, kept_only=False, seed=seed)
    warning = (
        f"warning: no AR-DDPG member of '{directory}' passed the ΔH rule "
        f"(H_th = {manifest['entropy_threshold']}); using all {len(members)} trained "
        "members"
    )
    return reference, members, warning


def load_ensemble(
    directory: str | Path, kept_only: bool = True, seed: int | None = None
) -> tuple[TrainedAgent, list[TrainedAgent]]:
    """The DDPG reference and the (kept) AR-DDPG members of one seed (the first if None)."""
    manifest = load_manifest(directory)
    seed = manifest["seeds"][0] if seed is None else seed
    rows = [m for m in manifest["members"] if m["seed"] == seed]
    reference = [m for m in rows if m["algorithm"] == "ddpg"]
    if not reference:
        raise CheckpointError(f"ensemble '{directory}' has no DDPG reference for seed {seed}")
    members = [m for m in rows if m["algorithm"] == "ar-ddpg" and (m["kept"] or not kept_only)]
    if not members:
        raise CheckpointError(
            f"ensemble '{directory}' has no AR-DDPG member that passed the ΔH rule "
            f"(H_th = {manifest['entropy_threshold']}); load it with kept_only=False or "
            "rebuild with a lower entropy_threshold"
        )
    root = Path(directory)
    return (
        TrainedAgent.load(root / reference[0]["directory"]),
        [TrainedAgent.load(root / m["directory"]) for m in members],
    )
