"""The evaluated methods and their labels: one place for the CLI, the pipeline and the report.

Labels: ``DDPG``; ``AR-DDPG α=<α>`` per member; the baselines ``PR-MDP``, ``NR-MDP``,
``AdvDDPG``; ``IFDS planner``; ``meta <SAMPLER> (<mode>)`` per sampler and mode (e.g.
``meta DTS (calibrated)``); and the report's ``best member (hindsight)`` reference.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

PLANNER = "IFDS planner"
REFERENCE = "DDPG"
HINDSIGHT = "best member (hindsight)"


def member_label(alpha: float) -> str:
    """``DDPG`` for α = 0, ``AR-DDPG α=<α>`` otherwise."""
    return REFERENCE if alpha == 0 else f"AR-DDPG α={alpha:g}"


def baseline_label(algorithm: str) -> str:
    """The algorithm's label (``PR-MDP``, …) from the registry; unknown names as they are."""
    from skyshield.agents.algorithms import ALGORITHMS

    info = ALGORITHMS.get(algorithm)
    return info.label if info is not None else algorithm


def meta_label(sampler: str, mode: str) -> str:
    """``meta <sampler label> (<mode>)``, e.g. ``meta DTS (calibrated)``."""
    from skyshield.meta.registry import SAMPLERS

    cls = SAMPLERS.get(sampler)
    return f"meta {cls.label if cls is not None else sampler} ({mode})"


#: How a shielded method is labelled (``evaluate(..., shield=…)``).
SHIELD_SUFFIX = " + shield"


@dataclass(frozen=True)
class MethodKey:
    """What a method is, for code to ask (its label is for people to read): ``kind`` is
    ``agent`` (DDPG, an AR-DDPG member, a baseline: ``algorithm`` the registry key, ``alpha``
    a member's α), ``planner``, ``meta`` (``sampler``, ``mode``), ``hindsight`` or, for a
    label SkyShield did not write, ``other``; ``shielded``: flown behind the shield.
    :func:`method_key` reads one from a label (the ``method`` column of the rows)."""

    kind: str
    algorithm: str = ""
    alpha: float = 0.0
    sampler: str = ""
    mode: str = ""
    shielded: bool = False
    text: str = ""  # an ``other`` method's label

    @property
    def label(self) -> str:
        return self.unshielded_label + (SHIELD_SUFFIX if self.shielded else "")

    @property
    def unshielded_label(self) -> str:
        if self.kind == "agent":
            if self.algorithm == "ar-ddpg":
                return member_label(self.alpha)
            return baseline_label(self.algorithm)
        if self.kind == "meta":
            return meta_label(self.sampler, self.mode)
        return {"planner": PLANNER, "hindsight": HINDSIGHT}.get(self.kind, self.text)

    @property
    def member(self) -> bool:
        """One of the ensemble's members: DDPG or an AR-DDPG member."""
        return self.kind == "agent" and self.algorithm in ("ddpg", "ar-ddpg")


def method_key(label: str) -> MethodKey:
    """The :class:`MethodKey` a label names (the inverse of :attr:`MethodKey.label`)."""
    return _method_key(str(label))


@functools.lru_cache(maxsize=1024)
def _method_key(label: str) -> MethodKey:
    from skyshield.agents.algorithms import ALGORITHMS
    from skyshield.meta.registry import SAMPLERS

    shielded = label.endswith(SHIELD_SUFFIX)
    text = label[: -len(SHIELD_SUFFIX)] if shielded else label
    if text == PLANNER:
        return MethodKey("planner", shielded=shielded)
    if text == HINDSIGHT:
        return MethodKey("hindsight", shielded=shielded)
    if text.startswith("AR-DDPG α="):
        return MethodKey("agent", "ar-ddpg", float(text.split("=", 1)[1]), shielded=shielded)
    for name, info in ALGORITHMS.items():
        if text == info.label:
            return MethodKey("agent", name, shielded=shielded)
    if text.startswith("meta ") and text.endswith(")") and " (" in text:
        sampler_label, mode = text[len("meta ") : -1].rsplit(" (", 1)
        sampler = next(
            (k for k, cls in SAMPLERS.items() if cls.label == sampler_label), sampler_label
        )
        return MethodKey("meta", sampler=sampler, mode=mode, shielded=shielded)
    return MethodKey("other", shielded=shielded, text=text)


def hindsight_candidates(methods: Sequence[str]) -> list[str]:
    """The single members a switcher chooses among (DDPG and the AR-DDPG members, unshielded)."""
    return sorted(m for m in set(methods) if method_key(m).member and not method_key(m).shielded)


def load_baselines(directory: str | Path, names: Sequence[str] | None = None) -> dict[str, Any]:
    """Trained baseline agents by algorithm name: ``names`` under ``directory``, or every
    run directory it holds."""
    from skyshield.agents.algorithms import BASELINES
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
