"""The evaluated methods and their labels: one place for the CLI, the pipeline and the report.

Labels: ``DDPG``; ``AR-DDPG α=<α>`` per member; the baselines ``PR-MDP``, ``NR-MDP``,
``AdvDDPG``; ``IFDS planner``; ``meta <SAMPLER> (<mode>)`` per sampler and mode (e.g.
``meta DTS (calibrated)``); and the report's ``best member (hindsight)`` reference.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from skyshield.agents.algorithms import ALGORITHMS, BASELINES
from skyshield.meta.registry import SAMPLERS

PLANNER = "IFDS planner"
REFERENCE = "DDPG"
HINDSIGHT = "best member (hindsight)"


def member_label(alpha: float) -> str:
    """``DDPG`` for α = 0, ``AR-DDPG α=<α>`` otherwise."""
    return REFERENCE if alpha == 0 else f"AR-DDPG α={alpha:g}"


def baseline_label(algorithm: str) -> str:
    """The algorithm's label (``PR-MDP``, …) from the registry; unknown names as they are."""
    info = ALGORITHMS.get(algorithm)
    return info.label if info is not None else algorithm


def meta_label(sampler: str, mode: str) -> str:
    """``meta <sampler label> (<mode>)``, e.g. ``meta DTS (calibrated)``."""
    cls = SAMPLERS.get(sampler)
    return f"meta {cls.label if cls is not None else sampler} ({mode})"


#: How a shielded method is labelled (``evaluate(..., shield=…)``).
SHIELD_SUFFIX = " + shield"


def hindsight_candidates(methods: Sequence[str]) -> list[str]:
    """The single members a switcher chooses among (DDPG and the AR-DDPG members, unshielded)."""
    return sorted(
        m
        for m in set(methods)
        if (m == REFERENCE or m.startswith("AR-DDPG")) and not m.endswith(SHIELD_SUFFIX)
    )


def load_baselines(directory: str | Path, names: Sequence[str] | None = None) -> dict[str, Any]:
    """Trained baseline agents by algorithm name: ``names`` under ``directory``, or every
    run directory it holds."""
    from skyshield.agents.policy import TrainedAgent

    directory = Path(directory)
    if names is not None:
        return {name: TrainedAgent.load(directory / name) for name in names}
    agents = {}
    for sub in sorted(p for p in directory.iterdir() if (p / "agent.json").is_file()):
        agent = TrainedAgent.load(sub)
        agents[agent.spec.algorithm if agent.spec.algorithm in BASELINES else agent.name] = agent
    return agents


def build_methods(
    reference,
    members,
    baselines: Mapping[str, Any],
    posteriors: Mapping[str, Any] | None,
    ev,
    seed: int = 0,
) -> dict[str, Any]:
    """The evaluated methods by label: DDPG, the AR-DDPG members, the baselines (by
    algorithm name), the planner, and a meta-policy per sampler in ``posteriors`` × mode of
    ``ev.modes`` (an :class:`~skyshield.config.EvalConfig`)."""
    from skyshield.meta.policy import build_meta_policy
    from skyshield.policies import FixedIFDSPlanner

    methods: dict[str, Any] = {REFERENCE: reference}
    methods.update({member_label(m.alpha): m for m in members})
    methods.update({baseline_label(name): agent for name, agent in baselines.items()})
    methods[PLANNER] = FixedIFDSPlanner()
    for sampler, posterior in (posteriors or {}).items():
        for mode in ev.modes:
            methods[meta_label(sampler, mode)] = build_meta_policy(
                reference,
                members,
                posterior=posterior,
                mode=mode,
                switch_every=ev.switch_every,
                window=ev.window,
                eps=ev.online_eps,
                fw_steps=ev.fw_steps,
                seed=seed,
            )
    return methods
