"""Typed training configuration, the ``smoke`` / ``demo`` / ``paper`` presets, and their loading.

A :class:`TrainConfig` is frozen and validated on construction: a wrong value raises
:class:`~skyshield.errors.ConfigError` naming the field. It is built from a preset, then a
TOML/YAML file, then ``key=value`` overrides (the CLI's ``--set``), in that order::

    config = resolve_config("demo", file="my.toml", overrides=["episodes=80", "gamma=0.98"])

The defaults are the paper's Appendix C (the ``paper`` preset).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, get_type_hints

from skyshield.errors import ConfigError
from skyshield.io import read_mapping_file

PRECONDITIONERS = ("moments", "rmsprop")
#: Safety constraints of training (see :mod:`skyshield.agents.lagrange`).
CONSTRAINTS = ("none", "lagrangian", "pid-lagrangian")
UPDATE_DTYPES = ("float32", "bfloat16")


class FrozenConfig:
    """Shared behaviour of the frozen config dataclasses."""

    if TYPE_CHECKING:  # what the @dataclass subclasses have, for dataclasses.fields/replace
        __dataclass_fields__: ClassVar[dict[str, dataclasses.Field[Any]]]

    def replace(self, **changes: Any) -> Any:
        """A validated copy with ``changes`` applied."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON/TOML-ready values (tuples become lists)."""
        return {
            f.name: (list(v) if isinstance(v := getattr(self, f.name), tuple) else v)
            for f in fields(self)
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], base: Any = None, where: str = "config") -> Any:
        """``base`` (the defaults if None) updated with ``data``; unknown keys are errors."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            plural = "s" if len(unknown) > 1 else ""
            raise ConfigError(
                f"{where}: unknown key{plural} {', '.join(map(repr, unknown))} "
                f"(known: {', '.join(sorted(known))})"
            )
        hints = get_type_hints(cls)
        try:
            values = {name: _coerce(name, value, hints[name]) for name, value in data.items()}
            return dataclasses.replace(base or cls(), **values)
        except ConfigError as exc:
            raise ConfigError(f"{where}: {exc}") from None


@dataclass(frozen=True)
class TrainConfig(FrozenConfig):
    """Everything a training run needs besides the algorithm, α and the seed.

    Attributes:
        scenario: training scenario (``train``, ``test`` or a scenario file).
        episodes: total training episodes per agent, exploration included (Appendix C: 200).
        exploration_episodes: first episodes flown with uniform random actions (for both
            players) and no updates; their rewards are the "exploration phase" of ΔH (30).
        num_envs: parallel envs feeding each agent's replay buffer.
        buffer_size: replay capacity per agent (1e6).
        batch_size: minibatch size N (128).
        gamma: discount γ (0.99).
        tau: soft target rate, ``target ← (1 − τ)·target + τ·online`` (0.01).
        hidden: hidden layer widths of every actor and critic (3 × 128).
        critic_lr: Adam learning rate of the critic (1e-3).
        player_lr: SGD learning rate η of the agent and adversary (0.01).
        player_momentum: SGD momentum of the agent and adversary (0.9).
        weight_decay: L2 weight decay of the agent and adversary (5e-4).
        langevin_noise: ψ, scale of the SGLD noise of AR-DDPG (eqs D4, D9, D10) (0.1).
        averaging: β, parameter averaging rate of AR-DDPG (eqs D11, D12) (0.9).
        preconditioner: SGLD noise model: ``moments`` (eq D4: diagonal running covariance of
            the gradients) or ``rmsprop`` (the public reference code's form).
        preconditioner_decay: ρ of eq D4 / the RMSProp decay (0.99).
        inner_steps: K_t, gradient iterations per update phase of Algorithm 1 (1).
        update_every: env steps (of all ``num_envs`` envs) between update phases (1).
        noise_mean, noise_std: Gaussian exploration noise added to each player's action
            (Appendix C: N(0.05, 0.02)), in the normalised action space [−1, 1].
        adversary_every: actor steps per adversary step for PR-MDP / NR-MDP (10).
        adversarial_obs_eps: FGSM budget of AdvDDPG's training perturbations, in normalised
            observation units (1.0).
        adversarial_obs_tries: step sizes sampled in (0, ε] per FGSM perturbation (10).
        eval_episodes: deterministic evaluation episodes (agent μ alone, no noise) flown at
            the end of training on seeds disjoint from the training envs'.
        checkpoint_every: a member's training episodes between its resumable checkpoints
            (1: after every episode, so a killed run loses at most one; 0: only at the end).
        torch_threads: CPU threads torch may use during training (0: leave torch's default,
            one per core); float32 updates spread whole members over them
            (:mod:`skyshield.agents.update_kernels`), so a single agent gains little.
        update_dtype: arithmetic of the hidden-to-hidden products in the learner's updates:
            ``float32``, or ``bfloat16`` (mixed precision: the weights, the first and last
            layers, losses, gradients and optimiser states stay float32, and acting,
            evaluation and saved models are float32 as well). bfloat16 updates run the
            torch passes; float32 ones the compiled kernels, faster at every population size
            measured on an AVX-512 BF16 CPU (not measured against them on AMX).
        tensorboard: also write TensorBoard event files (needs ``skyshield[tensorboard]``).
        alphas: adversary weights α the ensemble builder trains (0.1 … 0.5).
        entropy_threshold: H_th; ensemble members are kept while ΔH > H_th (nats).
        entropy_window: exploitation episodes per window of the ΔH estimate (30).
        constraint: ``none`` (the paper's learners), or a safety constraint every member
            trains under (:mod:`skyshield.agents.lagrange`): ``lagrangian`` (dual ascent) or
            ``pid-lagrangian``. A constrained member learns a cost critic beside its critic
            and its players ascend ``(Q − λ Q_c) / (1 + λ)``.
        cost_limit: ``d``, the episode cost (steps with a cost, undiscounted) a constrained
            member should stay below (0.0: none at all).
        cost_margin: metres of separation below which a step costs (0.0: only a step inside
            a protection sphere; the env's ``info["cost"]`` convention).
        lagrange_lr: ``η`` of the dual ascent on ``λ``, per episode (0.05).
        lagrange_init: ``λ`` before the first exploitation episode (0.0).
        pid_gains: ``(K_P, K_I, K_D)`` of the PID rule (0.1, 0.01, 0.01).
        cost_hidden: hidden layer widths of the cost critic (empty: ``hidden``). A smaller
            cost critic costs less per gradient step (``benchmarks/constrained_training.py``).
    """

    scenario: str = "train"
    episodes: int = 200
    exploration_episodes: int = 30
    num_envs: int = 1
    buffer_size: int = 1_000_000
    batch_size: int = 128
    gamma: float = 0.99
    tau: float = 0.01
    hidden: tuple[int, ...] = (128, 128, 128)
    critic_lr: float = 1e-3
    player_lr: float = 0.01
    player_momentum: float = 0.9
    weight_decay: float = 5e-4
    langevin_noise: float = 0.1
    averaging: float = 0.9
    preconditioner: str = "moments"
    preconditioner_decay: float = 0.99
    inner_steps: int = 1
    update_every: int = 1
    noise_mean: float = 0.05
    noise_std: float = 0.02
    adversary_every: int = 10
    adversarial_obs_eps: float = 1.0
    adversarial_obs_tries: int = 10
    eval_episodes: int = 10
    checkpoint_every: int = 1
    torch_threads: int = 0
    update_dtype: str = "float32"
    tensorboard: bool = False
    alphas: tuple[float, ...] = (0.1, 0.2, 0.3, 0.4, 0.5)
    entropy_threshold: float = 0.0
    entropy_window: int = 30
    constraint: str = "none"
    cost_limit: float = 0.0
    cost_margin: float = 0.0
    lagrange_lr: float = 0.05
    lagrange_init: float = 0.0
    pid_gains: tuple[float, ...] = (0.1, 0.01, 0.01)
    cost_hidden: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        check_field_types(self)
        positive_int = (
            "episodes",
            "num_envs",
            "buffer_size",
            "batch_size",
            "inner_steps",
            "update_every",
            "adversary_every",
            "adversarial_obs_tries",
            "entropy_window",
        )
        for name in positive_int:
            if getattr(self, name) < 1:
                field_error(name, "must be ≥ 1", getattr(self, name))
        for name in ("exploration_episodes", "eval_episodes", "checkpoint_every", "torch_threads"):
            if getattr(self, name) < 0:
                field_error(name, "must be ≥ 0", getattr(self, name))
        if self.exploration_episodes >= self.episodes:
            field_error(
                "exploration_episodes",
                f"must be < episodes ({self.episodes})",
                self.exploration_episodes,
            )
        unit_open = {
            "gamma": (0, 1),
            "tau": (0, 1),
            "player_momentum": (-1e-12, 1),
            "averaging": (0, 1 + 1e-12),
            "preconditioner_decay": (0, 1),
        }
        for name, (low, high) in unit_open.items():
            value = getattr(self, name)
            if not low < value < high:
                field_error(
                    name,
                    "must lie in (0, 1)" if name != "averaging" else "must lie in (0, 1]",
                    value,
                )
        for name in ("critic_lr", "player_lr"):
            if getattr(self, name) <= 0:
                field_error(name, "must be > 0", getattr(self, name))
        for name in ("weight_decay", "langevin_noise", "noise_std", "adversarial_obs_eps"):
            if getattr(self, name) < 0:
                field_error(name, "must be ≥ 0", getattr(self, name))
        if self.preconditioner not in PRECONDITIONERS:
            field_error(
                "preconditioner",
                f"must be one of {', '.join(PRECONDITIONERS)}",
                self.preconditioner,
            )
        if self.update_dtype not in UPDATE_DTYPES:
            field_error(
                "update_dtype", f"must be one of {', '.join(UPDATE_DTYPES)}", self.update_dtype
            )
        if not self.hidden or any(w < 1 for w in self.hidden):
            field_error("hidden", "must be a non-empty list of positive widths", list(self.hidden))
        if (
            not self.alphas
            or any(not 0 < a < 1 for a in self.alphas)
            or len(set(self.alphas)) != len(self.alphas)
        ):
            field_error(
                "alphas", "must be a non-empty list of distinct values in (0, 1)", list(self.alphas)
            )
        if self.constraint not in CONSTRAINTS:
            field_error("constraint", f"must be one of {', '.join(CONSTRAINTS)}", self.constraint)
        for name in ("cost_limit", "cost_margin", "lagrange_init"):
            if getattr(self, name) < 0:
                field_error(name, "must be a finite number ≥ 0", getattr(self, name))
        if self.lagrange_lr <= 0:
            field_error("lagrange_lr", "must be > 0", self.lagrange_lr)
        if len(self.pid_gains) != 3 or any(g < 0 for g in self.pid_gains):
            field_error(
                "pid_gains", "must be three gains (K_P, K_I, K_D) ≥ 0", list(self.pid_gains)
            )
        if any(w < 1 for w in self.cost_hidden):
            field_error("cost_hidden", "must be positive widths (or empty)", list(self.cost_hidden))
        if self.batch_size > self.buffer_size:
            field_error(
                "batch_size", f"must be ≤ buffer_size ({self.buffer_size})", self.batch_size
            )


def parse_override(text: str) -> Any:
    """A CLI value: TOML syntax when it parses (numbers, booleans, lists), else a string."""
    import tomllib

    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text.strip()


def _coerce(name: str, value: Any, hint: Any) -> Any:
    """``value`` converted to the field's type, or a ConfigError naming the field."""
    kind = hint if isinstance(hint, type) else getattr(hint, "__origin__", None)
    if kind is tuple:
        item = hint.__args__[0]
        if not isinstance(value, list | tuple):
            field_error(name, f"must be a list of {item.__name__}s", value)
        return tuple(_coerce(name, v, item) for v in value)
    if kind is bool:
        if not isinstance(value, bool):
            field_error(name, "must be true or false", value)
        return value
    if kind is int:
        if isinstance(value, bool) or not (
            isinstance(value, int) or (isinstance(value, float) and value.is_integer())
        ):
            field_error(name, "must be an integer", value)
        return int(value)
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            field_error(name, "must be a number", value)
        if not math.isfinite(value):
            field_error(name, "must be finite", value)
        return float(value)
    if kind is str:
        if not isinstance(value, str):
            field_error(name, "must be a string", value)
        return value
    raise TypeError(f"unsupported config type {hint!r}")  # pragma: no cover


def check_field_types(config: Any) -> None:
    hints = get_type_hints(type(config))
    for f in fields(config):
        value = getattr(config, f.name)
        coerced = _coerce(f.name, value, hints[f.name])
        if coerced != value or type(coerced) is not type(value):
            object.__setattr__(config, f.name, coerced)


def field_error(name: str, problem: str, value: Any) -> None:
    raise ConfigError(f"{name} {problem}, got {value!r}")


#: Named starting points. ``paper`` is Appendix C; ``paper-safe`` the same learners under a
#: safety constraint (a step costs within 1 m of a protection sphere, inside it included; at
#: most 1 such step per episode on average; dual ascent on λ; settings fixed before any
#: evaluation); ``demo`` trains in minutes on 2 cores; ``smoke`` in seconds (tests).
PRESETS: dict[str, TrainConfig] = {
    "paper": TrainConfig(),
    "paper-safe": TrainConfig(constraint="lagrangian", cost_margin=1.0, cost_limit=1.0),
    "demo": TrainConfig(
        episodes=60,
        exploration_episodes=10,
        num_envs=1,
        batch_size=64,
        hidden=(64, 64, 64),
        noise_mean=0.0,
        noise_std=0.1,
        eval_episodes=20,
        entropy_window=10,
    ),
    "smoke": TrainConfig(
        episodes=10,
        exploration_episodes=5,
        num_envs=2,
        batch_size=16,
        buffer_size=5_000,
        hidden=(16, 16),
        eval_episodes=2,
        adversarial_obs_tries=3,
        alphas=(0.1, 0.2),
        entropy_window=5,
    ),
}


def resolve_config(
    preset: str = "paper", file: str | Path | None = None, overrides: Sequence[str] = ()
) -> TrainConfig:
    """A preset, updated by a TOML/YAML ``file`` and then ``key=value`` ``overrides``."""
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r} (choose from {', '.join(PRESETS)})")
    config = PRESETS[preset]
    if file is not None:
        config = TrainConfig.from_dict(
            read_mapping_file(file, "config file"), config, where=f"config file '{file}'"
        )
    return apply_overrides(config, overrides)


def apply_overrides(config: Any, overrides: Sequence[str]) -> Any:
    """``config`` (any frozen config) updated with ``key=value`` items, in order."""
    for item in overrides:
        key, sep, text = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"override {item!r} must look like key=value")
        config = type(config).from_dict(
            {key.strip(): parse_override(text)}, config, where=f"override {item!r}"
        )
    return config


__all__ = [
    "PRESETS",
    "FrozenConfig",
    "TrainConfig",
    "apply_overrides",
    "check_field_types",
    "field_error",
    "parse_override",
    "resolve_config",
]
