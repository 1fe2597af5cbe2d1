"""A statistical encounter model: short, seeded encounters sampled at their closest approach.

Detect-and-avoid systems are judged over many encounters drawn from a documented model of
the geometry at the closest point of approach (CPA), the intruders' behaviour and the
sensing, as the MIT Lincoln Laboratory encounter models are used for RTCA DO-365 and ACAS X.
:class:`EncounterModel` is that model for SkyShield's world, and :class:`EncounterTraffic`
flies its encounters through the simulator (a :class:`~skyshield.envs.intruders.Traffic`).

**The ownship** flies the scenario's route (start ``(0, 2, 5)``, goal ``(10, 10, 5.5)``,
no start offset); its *nominal* path is the straight line to the goal at the attractive
flow's speed ``C`` (1 m/s), ``p_o(t) = s + C t û``.

**Each intruder** ``j`` is placed by its CPA with the nominal ownship, drawn per intruder:

* ``t_cpa``: time of the closest approach (s);
* ``d_cpa``: miss distance between the centres at the CPA (m; the protection radius is
  ``intruder_radius``, so ``d_cpa < R`` is a conflict if nobody manoeuvres);
* ``bearing``, ``elevation``: the direction the intruder approaches *from*, relative to the
  ownship's heading (degrees: bearing 0 ahead, 90 from the left; elevation above the
  horizontal);
* ``relative_speed``: the closing speed ``|v_i − v_o|`` (m/s);
* ``miss_angle``: where around the relative velocity the miss vector points (degrees).

so that ``v_rel = −relative_speed · d(bearing, elevation)``, ``v_i = v_o + v_rel`` and the
intruder is at ``p_o(t_cpa) + d_cpa · m̂`` at ``t_cpa`` with ``m̂ ⊥ v_rel``. Its class shapes
the rest of its trajectory (:data:`INTRUDER_CLASSES`), always inside its :class:`Envelope`:

* ``straight``: constant velocity ``v_i`` (a crosser at any angle);
* ``manoeuvre``: ``v_i`` from the end of a manoeuvre on, drawn at ``manoeuvre_end`` before
  the CPA; before it the intruder flew another velocity — turned by ``turn`` degrees, climbing
  ``climb`` m/s more or less, or at ``speed_change`` m/s more or less (one of the three, each
  with probability 1/3) — and changed to ``v_i`` at 90% of its envelope's acceleration and
  turn rate: an intruder that flies straight, then turns (climbs, speeds up) onto the UAV;
* ``random-acceleration``: ``v_i`` plus an Ornstein–Uhlenbeck deviation (``ou_sigma``
  horizontal and ``ou_sigma_vertical`` vertical, correlation time ``ou_time``), its steps held
  inside the envelope.

Per encounter: the ``sensing`` (``test``: perfect reports and fix; ``realistic``: the
realistic sensors of :class:`~skyshield.envs.sensors.SensorModel`), the number of intruders
(``counts``) and one intruder class for all of them (``classes``). Unused intruder slots are
parked 1 km away. An encounter ends ``after_cpa`` seconds after its last CPA, or at the goal.

**Draw order** (each encounter from its own generator, ``seeding.np_random(seed)``, so a
single env reset with that seed flies the same encounter): sensing, count, class, then for
every one of the ``max_intruders`` slots ``t_cpa, d_cpa, bearing, elevation,
relative_speed, miss_angle``, then the manoeuvre kinds of all slots, their
``manoeuvre_end``, magnitudes and signs, then (at reset) the Ornstein–Uhlenbeck draws.

The built-in model is ``standard`` (:func:`standard_model`, the table in
docs/encounters.md); your own is a TOML/YAML file (:func:`load_encounter_model`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from skyshield.envs.intruders import Envelope, TabulatedTraffic
from skyshield.envs.scenarios import (
    Obstacle,
    Scenario,
    named_or_file,
    test_scenario,
)
from skyshield.envs.scenarios import _integer as scenario_integer
from skyshield.envs.scenarios import _sensors as scenario_sensors
from skyshield.envs.sensors import SensorModel
from skyshield.errors import ConfigError
from skyshield.io import read_mapping_file

#: The intruder behaviour classes, in the order their index is drawn.
INTRUDER_CLASSES = ("straight", "manoeuvre", "random-acceleration")
#: The sensing conditions an encounter can be flown under.
SENSING = ("test", "realistic")
#: The manoeuvres of the ``manoeuvre`` class.
MANOEUVRES = ("turn", "climb", "speed")
#: Where unused intruder slots wait (m, each axis; slot j is 50 j m farther along x).
PARKED = 1.0e3
#: The geometry draws per intruder slot, in draw order.
GEOMETRY = ("t_cpa", "d_cpa", "bearing", "elevation", "relative_speed", "miss_angle")

Range = tuple[float, float]


@dataclass(frozen=True)
class IntruderClass:
    """One behaviour class: its weight among the classes and its performance envelope."""

    weight: float
    envelope: Envelope = field(default_factory=Envelope)


def _default_classes() -> dict[str, IntruderClass]:
    return {name: IntruderClass(1.0 / 3.0) for name in INTRUDER_CLASSES}


@dataclass(frozen=True)
class EncounterModel:
    """The distributions encounters are drawn from (see the module docstring); every
    range is a uniform distribution ``[low, high]``.

    Attributes:
        name: the model's name (``standard``, or a file's).
        sensing: weight of each sensing condition.
        counts: weight of each number of intruders.
        classes: each intruder class's weight and envelope.
        t_cpa, d_cpa, bearing, elevation, relative_speed, miss_angle: the CPA geometry.
        manoeuvre_end: seconds before the CPA at which a manoeuvre ends.
        turn: degrees turned (either way).
        climb: m/s of vertical speed changed (either way).
        speed_change: m/s of speed changed (either way).
        ou_time, ou_sigma, ou_sigma_vertical: the random-acceleration deviation.
        after_cpa: seconds an encounter lasts after its last CPA.
        intruder_radius: every intruder's protection radius (a sphere, m).
    """

    name: str = "standard"
    sensing: Mapping[str, float] = field(default_factory=lambda: {"test": 0.5, "realistic": 0.5})
    counts: Mapping[int, float] = field(
        default_factory=lambda: {1: 0.4, 2: 0.25, 3: 0.15, 4: 0.1, 6: 0.1}
    )
    classes: Mapping[str, IntruderClass] = field(default_factory=_default_classes)
    t_cpa: Range = (8.0, 12.0)
    d_cpa: Range = (0.0, 3.0)
    bearing: Range = (-180.0, 180.0)
    elevation: Range = (-15.0, 15.0)
    relative_speed: Range = (0.5, 2.5)
    miss_angle: Range = (0.0, 360.0)
    manoeuvre_end: Range = (1.0, 5.0)
    turn: Range = (30.0, 120.0)
    climb: Range = (0.3, 1.0)
    speed_change: Range = (0.3, 1.5)
    ou_time: float = 3.0
    ou_sigma: float = 0.4
    ou_sigma_vertical: float = 0.1
    after_cpa: float = 4.0
    intruder_radius: float = 1.0

    def __post_init__(self) -> None:
        _weights(self.sensing, "sensing", SENSING)
        counts = _weights(self.counts, "counts", None)
        if any(isinstance(k, bool) or not isinstance(k, int) or not 1 <= k <= 16 for k in counts):
            raise ConfigError("counts: each number of intruders must be an integer in 1–16")
        _weights({k: c.weight for k, c in self.classes.items()}, "classes", INTRUDER_CLASSES)
        for name in (*GEOMETRY, "manoeuvre_end", "turn", "climb", "speed_change"):
            low, high = getattr(self, name)
            if not (math.isfinite(low) and math.isfinite(high) and low <= high):
                raise ConfigError(f"{name}: must be [low, high] with low ≤ high, got {low, high}")
        if self.t_cpa[0] < 1.0 or self.t_cpa[1] > 60.0:
            raise ConfigError(f"t_cpa: must lie in [1, 60] s, got {self.t_cpa}")
        if self.d_cpa[0] < 0 or self.relative_speed[0] < 0:
            raise ConfigError("d_cpa and relative_speed must be ≥ 0")
        if not -90.0 <= self.elevation[0] <= self.elevation[1] <= 90.0:
            raise ConfigError(f"elevation: must lie in [−90, 90] degrees, got {self.elevation}")
        if self.manoeuvre_end[0] < 0 or self.turn[0] < 0 or self.climb[0] < 0:
            raise ConfigError("manoeuvre_end, turn and climb must be ≥ 0")
        if self.speed_change[0] < 0:
            raise ConfigError("speed_change must be ≥ 0")
        for name in ("ou_time", "after_cpa", "intruder_radius"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ConfigError(f"{name}: must be finite and > 0, got {getattr(self, name)}")
        for name in ("ou_sigma", "ou_sigma_vertical"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise ConfigError(f"{name}: must be finite and ≥ 0, got {getattr(self, name)}")
        speed = 1.0 + self.relative_speed[1]  # the nominal ownship flies at C = 1 m/s
        for cls_name, cls in self.classes.items():
            if cls.weight > 0 and cls.envelope.max_speed < speed:
                raise ConfigError(
                    f"classes.{cls_name}.envelope.max_speed: {cls.envelope.max_speed:g} m/s is "
                    f"below the fastest intruder the geometry draws ({speed:g} m/s: the "
                    "ownship's 1 m/s plus relative_speed's high end)"
                )

    # ------------------------------------------------------------------ views
    @property
    def max_intruders(self) -> int:
        return max(self.counts)

    @property
    def max_steps(self) -> int:
        """Steps of the longest encounter (ΔT = 0.1 s)."""
        return math.ceil((self.t_cpa[1] + self.after_cpa) / 0.1) + 1

    def scenario(self, sensing: str = "test", slots: int | None = None) -> Scenario:
        """The world the encounters are flown in: the test scenario's route without a start
        offset, ``slots`` (default ``max_intruders``) spheres of ``intruder_radius``, with
        ``sensing``'s sensors."""
        if sensing not in SENSING:
            raise ConfigError(f"sensing must be one of {', '.join(SENSING)}, got {sensing!r}")
        base = test_scenario()
        sphere = Obstacle.sphere(self.intruder_radius)
        n = self.max_intruders if slots is None else int(slots)
        return dataclasses.replace(
            base,
            name=f"encounters-{self.name}-{sensing}",
            obstacles=(sphere,) * n,
            path_sets=((base.path_sets[0][0],) * n,),
            start_noise=0.0,
            max_steps=self.max_steps,
            sensors=SensorModel() if sensing == "realistic" else None,
            encounters=self,
        )

    def traffic(self, slots: int | None = None) -> EncounterTraffic:
        """The encounters as traffic for :meth:`scenario` with the same ``slots``."""
        return EncounterTraffic(self, slots)

    def distributions(self) -> dict[str, Any]:
        """The model as a table: each draw and its distribution (docs, safety.json)."""
        table: dict[str, Any] = {
            "sensing": dict(self.sensing),
            "counts": {str(k): v for k, v in self.counts.items()},
            "classes": {
                k: {"weight": c.weight, **dataclasses.asdict(c.envelope)}
                for k, c in self.classes.items()
            },
        }
        for name in (*GEOMETRY, "manoeuvre_end", "turn", "climb", "speed_change"):
            table[name] = {"uniform": list(getattr(self, name))}
        for name in ("ou_time", "ou_sigma", "ou_sigma_vertical", "after_cpa", "intruder_radius"):
            table[name] = getattr(self, name)
        return table

    # --------------------------------------------------------------- sampling
    def sample(self, rng: np.random.Generator) -> Encounter:
        """One encounter's draws (see "Draw order" in the module docstring)."""
        n = self.max_intruders
        sensing = _choice(rng, self.sensing)
        count = int(_choice(rng, self.counts))
        cls = str(_choice(rng, {k: c.weight for k, c in self.classes.items()}))
        geometry = np.empty((n, len(GEOMETRY)))
        for j in range(n):
            for g, name in enumerate(GEOMETRY):
                low, high = getattr(self, name)
                geometry[j, g] = rng.uniform(low, high)
        kinds = rng.integers(len(MANOEUVRES), size=n)
        ends = rng.uniform(*self.manoeuvre_end, size=n)
        magnitude = np.empty(n)
        for j in range(n):
            magnitude[j] = rng.uniform(*getattr(self, _MAGNITUDE[MANOEUVRES[kinds[j]]]))
        signs = np.where(rng.random(n) < 0.5, -1.0, 1.0)
        return Encounter(str(sensing), count, cls, geometry, kinds, ends, magnitude * signs)

    def sensing_of(self, seed: int) -> str:
        """The sensing condition the encounter of ``seed`` is flown under (its first draw)."""
        from gymnasium.utils import seeding

        return str(_choice(seeding.np_random(int(seed))[0], self.sensing))


_MAGNITUDE = {"turn": "turn", "climb": "climb", "speed": "speed_change"}


@dataclass(frozen=True)
class Encounter:
    """One encounter's draws (``geometry``: ``(max_intruders, 6)`` in :data:`GEOMETRY`'s
    order; ``kinds``, ``manoeuvre_end``, ``change``: per slot, the manoeuvre and its signed
    magnitude)."""

    sensing: str
    count: int
    intruder_class: str
    geometry: np.ndarray
    kinds: np.ndarray
    manoeuvre_end: np.ndarray
    change: np.ndarray

    def primary(self) -> dict[str, float]:
        """The first intruder's geometry by name."""
        return {name: float(self.geometry[0, g]) for g, name in enumerate(GEOMETRY)}


def _choice(rng: np.random.Generator, weights: Mapping[Any, float]) -> Any:
    keys = list(weights)
    p = np.array([weights[k] for k in keys], dtype=np.float64)
    return keys[int(np.searchsorted(np.cumsum(p / p.sum()), rng.random(), side="right"))]


def _weights(weights: Mapping[Any, float], where: str, allowed) -> Mapping[Any, float]:
    if not isinstance(weights, Mapping) or not weights:
        raise ConfigError(f"{where}: must be a non-empty table of weights")
    for key, value in weights.items():
        if allowed is not None and key not in allowed:
            raise ConfigError(f"{where}.{key}: unknown (allowed: {', '.join(allowed)})")
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where}.{key}: weight must be a number, got {value!r}")
        if not (math.isfinite(value) and value >= 0):
            raise ConfigError(f"{where}.{key}: weight must be finite and ≥ 0, got {value!r}")
    if sum(weights.values()) <= 0:
        raise ConfigError(f"{where}: the weights must not all be 0")
    return weights


# ------------------------------------------------------------------ trajectories
def _frame(route: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The ownship's heading frame: x̂ the route's horizontal direction, ŷ to its left, ẑ up."""
    horizontal = np.array([route[0], route[1], 0.0])
    x = horizontal / np.linalg.norm(horizontal)
    z = np.array([0.0, 0.0, 1.0])
    return x, np.cross(z, x), z


def _unit(v: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.divide(v, norm, out=np.zeros_like(v), where=norm > 1e-12)


def envelope_step(
    v: np.ndarray, target: np.ndarray, envelope: Envelope, dt: float, share: float = 1.0
) -> np.ndarray:
    """The velocity one step after ``v`` (``(M, 3)``) on the way to ``target``, inside the
    envelope: the change clipped to ``share`` of the largest acceleration, the speed
    projected onto the largest, and the turn clamped to ``share`` of the largest turn rate
    (each of the three keeps the others: a projection onto a ball is non-expansive, and a
    rotation toward ``v`` at a fixed norm only shortens the change)."""
    step = target - v
    limit = share * envelope.max_acceleration * dt
    norm = np.linalg.norm(step, axis=1, keepdims=True)
    step = np.where(norm > limit, step * (limit / np.maximum(norm, 1e-300)), step)
    new = v + step
    speed = np.linalg.norm(new, axis=1, keepdims=True)
    new = np.where(
        speed > envelope.max_speed, new * (envelope.max_speed / np.maximum(speed, 1e-300)), new
    )
    # Turn clamp: rotate new toward v, in their plane, to at most the allowed angle.
    max_angle = math.radians(share * envelope.max_turn_rate) * dt
    nv, nn = np.linalg.norm(v, axis=1), np.linalg.norm(new, axis=1)
    cos = np.einsum("ij,ij->i", v, new) / np.maximum(nv * nn, 1e-300)
    angle = np.arccos(np.clip(cos, -1.0, 1.0))
    turn = (angle > max_angle) & (nv > 1e-9) & (nn > 1e-9)
    if turn.any():
        a = _unit(v[turn])
        perpendicular = new[turn] - np.einsum("ij,ij->i", new[turn], a)[:, None] * a
        b = _unit(perpendicular)
        new[turn] = nn[turn, None] * (math.cos(max_angle) * a + math.sin(max_angle) * b)
    return new


class EncounterTraffic(TabulatedTraffic):
    """The encounters of an :class:`EncounterModel`, each drawn at its reset from the env's
    generator and tabulated whole (positions and velocities at every step).

    After a reset, ``encounters[i]`` is env ``i``'s :class:`Encounter`. The ``draw`` of an
    episode is its intruder class's index in :data:`INTRUDER_CLASSES`. Each intruder declares
    its class's envelope (``declared_envelope``: ``(B, N, 2)`` maximum speed and
    acceleration, NaN in unused slots), as a broadcast declares its emitter category; the
    shield's reachable sets read it.

    Args:
        model: the encounter model.
        slots: intruder slots (default ``max_intruders``); an encounter with more intruders
            raises ``ValueError`` at its reset. Slots beyond an encounter's count are parked
            1 km away, where the flow field feels them only to rounding: the safety case flies
            each encounter with exactly its intruders (``slots = count``).
    """

    def __init__(self, model: EncounterModel, slots: int | None = None) -> None:
        self.model = model
        self.encounters: list[Encounter | None] = []
        n = model.max_intruders if slots is None else int(slots)
        if not 1 <= n <= model.max_intruders:
            raise ConfigError(f"slots must be in 1–{model.max_intruders}, got {slots}")
        super().__init__(n, model.max_steps)
        self.scenario = model.scenario(slots=n)

    def bind(self, num_envs: int, dt: float) -> None:
        if abs(dt - 0.1) > 1e-12:
            raise ConfigError("the encounter model is tabulated at ΔT = 0.1 s (physics.dt)")
        super().bind(num_envs, dt)
        self.encounters = [None] * num_envs
        self.declared_envelope = np.full((num_envs, self.num_intruders, 2), np.nan)

    def fill(
        self, idx: np.ndarray, rngs: Sequence[np.random.Generator]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        model, n, t, dt = self.model, self.num_intruders, self.max_steps, self.dt
        draws = [model.sample(rngs[int(i)]) for i in idx]
        if max(e.count for e in draws) > n:
            raise ValueError(f"an encounter has more intruders than the {n} slots of its world")
        for i, e in zip(idx, draws, strict=True):
            self.encounters[int(i)] = e
            self.draw[int(i)] = INTRUDER_CLASSES.index(e.intruder_class)
            declared = model.classes[e.intruder_class].envelope
            self.declared_envelope[int(i)] = np.nan
            self.declared_envelope[int(i), : e.count] = (
                declared.max_speed,
                declared.max_acceleration,
            )
        k = len(draws)
        start = np.asarray(self.scenario.start, dtype=np.float64)
        route = np.asarray(self.scenario.goal, dtype=np.float64) - start
        heading = route / np.linalg.norm(route)
        x, y, z = _frame(route)
        own_velocity = 1.0 * heading  # the attractive flow's speed C
        geometry = np.stack([e.geometry[:n] for e in draws])  # (K, N, 6)
        t_cpa, d_cpa, bearing, elevation, rel_speed, miss = np.moveaxis(geometry, -1, 0)
        b, el = np.radians(bearing), np.radians(elevation)
        comes_from = (
            (np.cos(el) * np.cos(b))[..., None] * x
            + (np.cos(el) * np.sin(b))[..., None] * y
            + np.sin(el)[..., None] * z
        )
        v_rel = -rel_speed[..., None] * comes_from
        v_post = own_velocity + v_rel  # (K, N, 3)
        # Two unit vectors perpendicular to v_rel: the miss vector lies in their plane.
        e1 = _unit(np.cross(comes_from, z))
        degenerate = np.linalg.norm(np.cross(comes_from, z), axis=-1) < 1e-9
        e1[degenerate] = x
        e2 = np.cross(comes_from, e1)
        psi = np.radians(miss)[..., None]
        cpa_point = (
            start + own_velocity * t_cpa[..., None] + d_cpa[..., None] * (np.cos(psi) * e1)
        ) + d_cpa[..., None] * (np.sin(psi) * e2)
        velocities = np.repeat(v_post[:, :, None, :], t + 1, axis=2)  # (K, N, T+1, 3)
        classes = np.array([INTRUDER_CLASSES.index(e.intruder_class) for e in draws])
        for c, name in enumerate(INTRUDER_CLASSES):
            rows = np.flatnonzero(classes == c)
            if rows.size == 0 or name == "straight":
                continue
            envelope = model.classes[name].envelope
            if name == "manoeuvre":
                velocities[rows] = self._manoeuvres(
                    [draws[r] for r in rows], v_post[rows], t_cpa[rows], envelope
                )
            else:
                velocities[rows] = self._random(
                    [rngs[int(idx[r])] for r in rows], v_post[rows], envelope
                )
        # Positions: the velocities integrated (trapezoid) through the CPA point at t_cpa.
        increments = 0.5 * (velocities[:, :, 1:] + velocities[:, :, :-1]) * dt
        cumulative = np.concatenate([np.zeros((k, n, 1, 3)), np.cumsum(increments, axis=2)], axis=2)
        anchor = np.clip(np.rint(t_cpa / dt).astype(np.int64), 0, t)  # (K, N)
        kk, nn = np.meshgrid(np.arange(k), np.arange(n), indexing="ij")
        at_anchor = cpa_point + velocities[kk, nn, anchor] * (anchor * dt - t_cpa)[..., None]
        positions = at_anchor[:, :, None, :] + cumulative - cumulative[kk, nn, anchor][:, :, None]
        # Unused slots: parked, still.
        count = np.array([e.count for e in draws])
        unused = np.arange(n)[None, :] >= count[:, None]  # (K, N)
        parked = PARKED + np.array([[50.0 * j, 0.0, 0.0] for j in range(n)])  # (N, 3)
        positions = np.where(unused[..., None, None], parked[None, :, None, :], positions)
        velocities = np.where(unused[..., None, None], 0.0, velocities)
        last_cpa = np.where(unused, -np.inf, t_cpa).max(axis=1)
        end = np.ceil((last_cpa + model.after_cpa) / dt).astype(np.int64)
        return positions, velocities, end

    def _manoeuvres(
        self, draws: list[Encounter], v_post: np.ndarray, t_cpa: np.ndarray, envelope: Envelope
    ) -> np.ndarray:
        """``(K, N, T+1, 3)`` velocities: ``v_post`` from each manoeuvre's end on; before it,
        built backward in time with :func:`envelope_step` toward the pre-manoeuvre velocity
        (the envelope's limits hold either way in time), then held."""
        t, dt = self.max_steps, self.dt
        k, n = v_post.shape[:2]
        kinds = np.stack([e.kinds[:n] for e in draws])
        change = np.stack([e.change[:n] for e in draws])
        ends = np.stack([e.manoeuvre_end[:n] for e in draws])
        pre = v_post.copy()
        turn = kinds == MANOEUVRES.index("turn")
        angle = np.radians(change) * turn
        c, s = np.cos(-angle), np.sin(-angle)
        pre[..., 0] = c * v_post[..., 0] - s * v_post[..., 1]
        pre[..., 1] = s * v_post[..., 0] + c * v_post[..., 1]
        climb = kinds == MANOEUVRES.index("climb")
        pre[..., 2] -= np.where(climb, change, 0.0)
        speed = kinds == MANOEUVRES.index("speed")
        now = np.linalg.norm(v_post, axis=-1)
        before = np.clip(now - change, 0.0, envelope.max_speed)
        scale = np.divide(before, now, out=np.ones_like(now), where=now > 1e-9)
        pre = np.where(speed[..., None], v_post * scale[..., None], pre)
        norm = np.linalg.norm(pre, axis=-1, keepdims=True)  # a climb may exceed the speed
        pre = np.where(
            norm > envelope.max_speed, pre * (envelope.max_speed / np.maximum(norm, 1e-300)), pre
        )
        end_step = np.clip(np.rint((t_cpa - ends) / dt).astype(np.int64), 0, t)  # (K, N)
        out = np.repeat(v_post[:, :, None, :], t + 1, axis=2)
        v = v_post.reshape(-1, 3).copy()
        target = pre.reshape(-1, 3)
        last = end_step.reshape(-1)
        flat = out.reshape(k * n, t + 1, 3)
        for step in range(t - 1, -1, -1):  # backward from the manoeuvre's end
            active = step < last
            if not active.any():
                continue
            moved = envelope_step(v[active], target[active], envelope, dt, share=0.9)
            v[active] = moved
            flat[active, step] = moved
        return flat.reshape(k, n, t + 1, 3)

    def _random(
        self, rngs: list[np.random.Generator], v_post: np.ndarray, envelope: Envelope
    ) -> np.ndarray:
        """``(K, N, T+1, 3)`` velocities: ``v_post`` plus an Ornstein–Uhlenbeck deviation,
        stepped inside the envelope."""
        model, t, dt = self.model, self.max_steps, self.dt
        k, n = v_post.shape[:2]
        sigma = np.array([model.ou_sigma, model.ou_sigma, model.ou_sigma_vertical])
        decay = math.exp(-dt / model.ou_time)
        # Drawn for every slot of the model, so that an encounter is the same in any world.
        slots = model.max_intruders
        noise = np.stack([rng.standard_normal((t + 1, slots, 3))[:, :n] for rng in rngs])
        deviation = np.empty_like(noise)
        deviation[:, 0] = sigma * noise[:, 0]
        kick = math.sqrt(1.0 - decay * decay) * sigma
        for step in range(1, t + 1):
            deviation[:, step] = decay * deviation[:, step - 1] + kick * noise[:, step]
        out = np.empty((k, n, t + 1, 3))
        v = (v_post + deviation[:, 0]).reshape(-1, 3)
        norm = np.linalg.norm(v, axis=1, keepdims=True)
        v = np.where(
            norm > envelope.max_speed, v * (envelope.max_speed / np.maximum(norm, 1e-300)), v
        )
        out.reshape(k * n, t + 1, 3)[:, 0] = v
        flat_post = v_post.reshape(-1, 3)
        for step in range(1, t + 1):
            target = flat_post + deviation[:, step].reshape(-1, 3)
            v = envelope_step(v, target, envelope, dt)
            out.reshape(k * n, t + 1, 3)[:, step] = v
        return out


# ------------------------------------------------------------------ the models
def standard_model() -> EncounterModel:
    """The built-in ``standard`` model (the table in docs/encounters.md)."""
    return EncounterModel()


BUILTIN_MODELS = {"standard": standard_model}


def get_encounter_model(spec: str | Path | EncounterModel) -> EncounterModel:
    """A model from a built-in name (``standard``), a TOML/YAML file, or as is."""
    if isinstance(spec, EncounterModel):
        return spec
    return named_or_file(spec, BUILTIN_MODELS, load_encounter_model, "encounter model")


_RANGES = (*GEOMETRY, "manoeuvre_end", "turn", "climb", "speed_change")
_SCALARS = ("ou_time", "ou_sigma", "ou_sigma_vertical", "after_cpa", "intruder_radius")
_ENVELOPE_KEYS = {f.name for f in dataclasses.fields(Envelope)}


def load_encounter_model(path: str | Path) -> EncounterModel:
    """Read a model file: the ``standard`` model's fields, overridden key by key; every
    problem names the file and the field (ConfigError)."""
    path = Path(path)
    data = read_mapping_file(path, "encounter model file")
    try:
        return encounter_model_from_dict(data, default_name=path.stem)
    except ConfigError as exc:
        raise ConfigError(f"encounter model file '{path}': {exc}") from None


def encounter_model_from_dict(data: Mapping[str, Any], default_name: str = "custom"):
    """Build a model from parsed TOML/YAML: ranges as ``[low, high]``, ``sensing`` and
    ``counts`` as tables of weights, ``[classes.NAME]`` with ``weight`` and ``envelope``."""
    allowed = {"name", "sensing", "counts", "classes", *_RANGES, *_SCALARS}
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise ConfigError(f"{unknown[0]}: unknown key (allowed: {', '.join(sorted(allowed))})")
    fields: dict[str, Any] = {"name": data.get("name", default_name)}
    if not isinstance(fields["name"], str) or not fields["name"]:
        raise ConfigError("name: must be a non-empty string")
    for name in _RANGES:
        if name in data:
            value = data[name]
            if not (isinstance(value, list | tuple) and len(value) == 2):
                raise ConfigError(f"{name}: must be [low, high], got {value!r}")
            fields[name] = (_number(value[0], name), _number(value[1], name))
    for name in _SCALARS:
        if name in data:
            fields[name] = _number(data[name], name)
    if "sensing" in data:
        fields["sensing"] = _table(data["sensing"], "sensing")
    if "counts" in data:
        raw = _table(data["counts"], "counts")
        counts = {}
        for key, weight in raw.items():
            try:
                counts[int(key)] = weight
            except ValueError:
                raise ConfigError(f"counts.{key}: must be a number of intruders") from None
        fields["counts"] = counts
    if "classes" in data:
        raw = _table(data["classes"], "classes")
        classes = {}
        for cls_name, spec in raw.items():
            if cls_name not in INTRUDER_CLASSES:
                raise ConfigError(
                    f"classes.{cls_name}: unknown class (allowed: {', '.join(INTRUDER_CLASSES)})"
                )
            if not isinstance(spec, Mapping):
                raise ConfigError(f"classes.{cls_name}: must be a table (weight, envelope)")
            extra = sorted(set(spec) - {"weight", "envelope"})
            if extra:
                raise ConfigError(f"classes.{cls_name}.{extra[0]}: unknown key")
            envelope = spec.get("envelope", {})
            if not isinstance(envelope, Mapping):
                raise ConfigError(f"classes.{cls_name}.envelope: must be a table")
            bad = sorted(set(envelope) - _ENVELOPE_KEYS)
            if bad:
                raise ConfigError(
                    f"classes.{cls_name}.envelope.{bad[0]}: unknown key (allowed: "
                    f"{', '.join(sorted(_ENVELOPE_KEYS))})"
                )
            try:
                env = Envelope(**envelope)
            except ConfigError as exc:
                raise ConfigError(f"classes.{cls_name}.{exc}") from None
            classes[cls_name] = IntruderClass(spec.get("weight", 1.0), env)
        fields["classes"] = classes
    return EncounterModel(**fields)


def _table(value: Any, where: str) -> dict:
    if not isinstance(value, Mapping):
        raise ConfigError(f"{where}: must be a table")
    return dict(value)


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"{where}: must be a number, got {value!r}")
    if not math.isfinite(value):
        raise ConfigError(f"{where}: must be finite, got {value!r}")
    return float(value)


def scenario_from_table(data: dict, name: str) -> Scenario:
    """A scenario file with an ``[encounters]`` table: the encounter model's world (its
    route, intruders and envelopes; docs/encounters.md), with the file's ``sensors``."""
    clash = sorted(set(data) - {"name", "encounters", "sensors", "max_steps"})
    if clash:
        raise ConfigError(f"{clash[0]}: not allowed beside [encounters] (the model sets it)")
    raw = data["encounters"]
    if isinstance(raw, str):
        model = get_encounter_model(raw)
    elif isinstance(raw, dict):
        try:
            model = encounter_model_from_dict(raw, default_name=name)
        except ConfigError as exc:
            raise ConfigError(f"encounters.{exc}") from None
    else:
        raise ConfigError("encounters: must be a model name, a model file or a table")
    scenario = model.scenario()
    return dataclasses.replace(
        scenario,
        name=name,
        sensors=scenario_sensors(data.get("sensors")),
        max_steps=scenario_integer(data.get("max_steps", scenario.max_steps), "max_steps"),
    )
