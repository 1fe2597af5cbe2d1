"""The meta-policy's registries: samplers by name, and the modes a meta-policy runs in.

Adding a sampler is one file plus one line here (docs/architecture.md): a
:class:`~skyshield.meta.samplers.Sampler` subclass with a unique ``name`` and ``label``, added
to the tuple of :data:`SAMPLERS`. The CLI, :class:`~skyshield.evaluation.config.EvalConfig`,
calibration and the report read this table.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from skyshield.errors import ConfigError
from skyshield.meta.changepoint import CUSUMUCB, MUCB, GLRklUCB
from skyshield.meta.samplers import (
    UCB1,
    DiscountedThompsonSampling,
    DiscountedUCB,
    EpsilonGreedy,
    Sampler,
    SlidingWindowUCB,
    ThompsonSampling,
    UniformRandom,
)

SAMPLERS: dict[str, type[Sampler]] = {
    cls.name: cls
    for cls in (
        DiscountedThompsonSampling,
        ThompsonSampling,
        UCB1,
        EpsilonGreedy,
        DiscountedUCB,
        SlidingWindowUCB,
        UniformRandom,
        GLRklUCB,
        MUCB,
        CUSUMUCB,
    )
}

#: The samplers an evaluation flies by default (the paper's and the ablation's; the
#: change-point samplers are for the adaptive mode and campaigns, and can be named).
EVALUATED_SAMPLERS: tuple[str, ...] = (
    "dts",
    "ts",
    "ucb",
    "epsilon-greedy",
    "discounted-ucb",
    "sliding-window-ucb",
    "random",
)


def check_sampler_name(name: str) -> None:
    """ConfigError unless ``name`` is one of :data:`SAMPLERS`."""
    if name not in SAMPLERS:
        raise ConfigError(f"unknown sampler {name!r} (choose from {', '.join(SAMPLERS)})")


def make_sampler(
    name: str,
    num_arms: int,
    seed: int = 0,
    settings: Mapping[str, Any] | None = None,
    **params: Any,
) -> Sampler:
    """A sampler by name (ConfigError for an unknown name or bad parameters).

    ``settings`` are run-wide values (e.g. an evaluation's ``discount``): each applies to the
    samplers that have a parameter of that name, the others keep their own defaults.
    ``params`` are this sampler's own parameters (an unknown one is an error).
    """
    check_sampler_name(name)
    cls = SAMPLERS[name]
    shared = {k: v for k, v in (settings or {}).items() if k in cls.parameters()}
    try:
        return cls(num_arms, seed, **{**shared, **params})
    except TypeError as exc:
        raise ConfigError(f"sampler {name!r}: {exc}") from None


def sampler_from_state(state: dict[str, Any]) -> Sampler:
    """Rebuild a sampler from :meth:`Sampler.state` (statistics included)."""
    sampler = make_sampler(
        state["name"], int(state["num_arms"]), int(state["seed"]), **state.get("params", {})
    )
    stats = state.get("stats", {})
    if not isinstance(stats, dict):
        raise ValueError(f"sampler statistics must be a table, got {stats!r}")
    sampler.load_stats(stats)
    sampler.t = int(state.get("t", 0))
    return sampler


#: The meta-policy's modes (:class:`~skyshield.meta.MetaPolicy`).
MODES: dict[str, str] = {
    "calibrated": "sample from the posterior learned in calibration (the paper)",
    "online": "also reward the played arm with a live self-induced value shift",
    "adaptive": "fly the member a condition table rates best in the condition an attack "
    "detector reads (without a table: reward the played arm with how it flew)",
}

#: The modes an evaluation flies by default (the paper's two; ``adaptive`` is measured in
#: campaigns, :mod:`skyshield.evaluation.campaign`, and can be named).
EVALUATED_MODES: tuple[str, ...] = ("calibrated", "online")
