"""Sensors that behave like sensors: the ``realistic`` scenario's models (docs/safety.md).

The ``paper`` preset flies perfect sensors (believed position = true position, intruder
reports = the true obstacle states, no wind), so the reproduction is unchanged. A scenario
with a :class:`SensorModel` (the built-in ``realistic`` scenario, or a scenario file's
``[sensors]`` table) adds, in the simulator:

* **GNSS position noise** on the position fix (white, per axis);
* **odometry** (an inertial/visual dead-reckoning channel): the true velocity plus white
  noise plus a bias that drifts as a random walk;
* a **navigation filter** fusing the two (a complementary filter: dead reckoning predicts,
  the GNSS innovation corrects with gain ``fusion_gain``), with a **GNSS integrity monitor**
  (:class:`CusumTest` on the normalised innovation); on alarm the UAV navigates on dead
  reckoning alone for the rest of the episode, and the episode is flagged;
* **wind**: a first-order Gauss–Markov gust (the Dryden model's low-order form) on the true
  motion, the part the velocity controller does not reject;
* **intruder reports** (ADS-B / Remote ID surveillance, :mod:`skyshield.envs.surveillance`)
  broadcast every ``report_period`` steps, ``report_latency`` steps old, each message lost
  with probability ``report_drop``, extrapolated onboard at the reported velocity;
* an **onboard short-range sensor** (radar / camera) that measures the obstacles within
  ``detection_range`` relative to the UAV, for the plausibility check on reported tracks.

The magnitudes and their sources are in docs/safety.md ("Sensors"). Every draw comes from
the env's own streams (:class:`EnvStreams`), seeded at its reset from its episode's own
generator: the same seed flies the same noise, in a batch of any size and order or alone,
and a reset of some envs leaves the others' noise as it was.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from skyshield.errors import ConfigError


class _Pool:
    """Each env's next values of one kind of draw, taken from its generator a block at a time
    (one call per env per block instead of one per draw). A refill keeps an env's unread
    values and appends its generator's next ones, so every env reads exactly its generator's
    stream, whenever its block is refilled."""

    def __init__(self, draw: Callable[[np.random.Generator, int], np.ndarray], num_envs: int):
        self.draw = draw
        self.values = np.zeros((num_envs, 0))
        self.used = np.zeros(num_envs, dtype=np.int64)

    def empty(self, env: int) -> None:
        self.used[env] = self.values.shape[1]

    def _refill(
        self, generator: Callable[[int], np.random.Generator], envs: np.ndarray, end: int
    ) -> None:
        """Envs ``envs``: their unread values (up to ``end``) first, then fresh ones."""
        block = self.values.shape[1]
        for i in envs:
            left = self.values[i, self.used[i] : end].copy()
            self.values[i, : left.size] = left
            self.values[i, left.size :] = self.draw(generator(int(i)), block - left.size)
            self.used[i] = 0

    def take(
        self, generator: Callable[[int], np.random.Generator], k: int, rows: np.ndarray
    ) -> np.ndarray:
        if k > self.values.shape[1]:  # a block holds at least eight of the largest draw
            old = self.values.shape[1]
            grown = np.zeros((self.values.shape[0], max(256, 8 * k)))
            grown[:, :old] = self.values
            self.values = grown
            self._refill(generator, np.arange(self.values.shape[0]), old)
        block = self.values.shape[1]
        self._refill(generator, rows[self.used[rows] + k > block], block)
        start = self.used[rows]
        self.used[rows] += k
        if rows.size and (start == start[0]).all():
            return self.values[rows, start[0] : start[0] + k]
        return self.values[rows[:, None], start[:, None] + np.arange(k)]


class EnvStreams:
    """One random generator per env of a batch.

    Env ``i`` draws only from its own generator, which :meth:`reseed` replaces when its
    episode starts, so what env ``i`` draws depends on its own episode alone: not on the
    batch's size, on the other envs' seeds, or on which of them reset when. Each draw is
    stacked with the env first, ``(B, *shape)``, or ``(len(rows), *shape)`` for the envs
    ``rows``; positions, component-first ``(3, B)``, take the transpose. Normal and uniform
    values are drawn a block of 256 per env at a time: a step is one indexing of the blocks,
    with a Python loop over the envs only every few dozen steps, to refill them.

    Args:
        num_envs: the batch size ``B``.
        seed: the generators' seed until an env is reseeded.
    """

    def __init__(self, num_envs: int, seed: int = 0) -> None:
        self.seed = seed
        # Made at first use (a simulator without sensors never draws, and every env that
        # does is reseeded at its reset first).
        self._generators: list[np.random.Generator | None] = [None] * num_envs
        self._normal = _Pool(lambda g, n: g.standard_normal(n), num_envs)
        self._uniform = _Pool(lambda g, n: g.random(n), num_envs)

    def generator(self, env: int) -> np.random.Generator:
        """Env ``env``'s generator."""
        g = self._generators[env]
        if g is None:
            g = self._generators[env] = np.random.default_rng(
                np.random.SeedSequence([self.seed, env])
            )
        return g

    def reseed(self, env: int, seed: np.random.SeedSequence) -> None:
        """Env ``env`` draws from a new generator (its episode starts)."""
        self._generators[env] = np.random.default_rng(seed)
        self._normal.empty(env)
        self._uniform.empty(env)

    def _rows(self, rows: np.ndarray | None) -> np.ndarray:
        if rows is None:
            return np.arange(len(self._generators))
        return np.asarray(rows, dtype=np.int64)

    def standard_normal(self, shape: tuple[int, ...], rows: np.ndarray | None = None) -> np.ndarray:
        """``(envs, *shape)`` standard normal draws, each env's from its own generator."""
        picked = self._rows(rows)
        k = math.prod(shape)
        return self._normal.take(self.generator, k, picked).reshape(picked.size, *shape)

    def random(self, shape: tuple[int, ...], rows: np.ndarray | None = None) -> np.ndarray:
        """``(envs, *shape)`` uniform draws on [0, 1)."""
        picked = self._rows(rows)
        k = math.prod(shape)
        return self._uniform.take(self.generator, k, picked).reshape(picked.size, *shape)

    def integers(
        self, high: int, shape: tuple[int, ...], rows: np.ndarray | None = None
    ) -> np.ndarray:
        """``(envs, *shape)`` integers in [0, high), straight from each env's generator (for
        draws at a reset: one call per env)."""
        picked = self._rows(rows)
        out = np.zeros((picked.size, *shape), dtype=np.int64)
        for k, i in enumerate(picked):
            out[k] = self.generator(int(i)).integers(high, size=shape)
        return out


@dataclass(frozen=True)
class SensorModel:
    """Noise, disturbance and message-loss magnitudes (defaults: the ``realistic`` scenario).

    Attributes:
        gnss_noise, gnss_vertical_noise: σ of the GNSS fix per horizontal / vertical axis (m).
        odometry_noise: σ of the white noise on the odometry velocity per axis (m/s).
        odometry_bias_walk: random-walk intensity of the odometry bias (m/s per √s).
        fusion_gain: the navigation filter's correction gain per fix, in (0, 1].
        integrity: run the GNSS integrity monitor (CUSUM on the innovation).
        integrity_drift: the CUSUM's allowance ν per step, in units of the innovation's
            clean mean (the statistic is ``z / E[z] − 1 − ν``).
        integrity_threshold: the CUSUM's alarm threshold h (tuned for ≤ 1% false alarms
            per clean flight: docs/safety.md).
        wind_gust: σ of the horizontal gust per axis (m/s); the vertical one is half.
        wind_time: the gust's correlation time (s).
        report_period: steps between an intruder's broadcasts (≥ 1).
        report_latency: age of a broadcast state when it is received (steps, ≥ 0).
        report_drop: probability that a broadcast is lost, in [0, 1).
        detection_range: range of the onboard short-range sensor (m; 0: none).
        detection_noise: σ of its relative-position measurement per axis (m).
    """

    gnss_noise: float = 0.02
    gnss_vertical_noise: float = 0.04
    odometry_noise: float = 0.02
    odometry_bias_walk: float = 0.002
    fusion_gain: float = 0.1
    integrity: bool = True
    integrity_drift: float = 1.0
    integrity_threshold: float = 25.0
    wind_gust: float = 0.1
    wind_time: float = 2.0
    report_period: int = 5
    report_latency: int = 3
    report_drop: float = 0.1
    detection_range: float = 3.0
    detection_noise: float = 0.05

    def __post_init__(self) -> None:
        for name in (
            "gnss_noise",
            "gnss_vertical_noise",
            "odometry_noise",
            "odometry_bias_walk",
            "wind_gust",
            "detection_range",
            "detection_noise",
            "integrity_drift",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ConfigError(f"sensors.{name}: must be ≥ 0, got {value}")
        if not 0.0 < self.fusion_gain <= 1.0:
            raise ConfigError(f"sensors.fusion_gain: must be in (0, 1], got {self.fusion_gain}")
        if self.integrity and not (self.gnss_noise > 0.0 and self.gnss_vertical_noise > 0.0):
            raise ConfigError(
                "sensors.integrity: the integrity test normalises the GNSS innovation by "
                "the fix's noise; it needs gnss_noise and gnss_vertical_noise > 0 (or "
                "integrity = false)"
            )
        if not self.integrity_threshold > 0.0:
            raise ConfigError("sensors.integrity_threshold: must be positive")
        if not self.wind_time > 0.0:
            raise ConfigError(f"sensors.wind_time: must be positive, got {self.wind_time}")
        if self.report_period < 1 or self.report_latency < 0:
            raise ConfigError("sensors.report_period must be ≥ 1 and report_latency ≥ 0")
        if not 0.0 <= self.report_drop < 1.0:
            raise ConfigError(f"sensors.report_drop: must be in [0, 1), got {self.report_drop}")

    @property
    def gnss_sigma(self) -> np.ndarray:
        """``(3, 1)`` σ of the fix per axis."""
        return np.array([[self.gnss_noise], [self.gnss_noise], [self.gnss_vertical_noise]])


#: The protection level's multiplier of the dead-reckoning σ (a normal tail of about 10⁻⁷).
PROTECTION_LEVEL_K = 5.33


class CusumTest:
    """One-sided CUSUM on a positive per-step statistic, batched over ``B`` episodes.

    ``g_t = max(0, g_{t−1} + x_t − ν)``, alarm when ``g_t > h`` (Page 1954). ``x_t`` is the
    statistic normalised so that its clean mean is 0 (the caller's job), ``ν`` the allowance
    and ``h`` the threshold: a larger ``h`` trades detection delay for fewer false alarms.
    An alarm latches until :meth:`reset`.
    """

    def __init__(self, num_envs: int, allowance: float, threshold: float) -> None:
        self.allowance, self.threshold = float(allowance), float(threshold)
        self.score = np.zeros(num_envs)
        self.alarm = np.zeros(num_envs, dtype=bool)

    def reset(self, mask: np.ndarray) -> None:
        self.score[mask] = 0.0
        self.alarm[mask] = False

    def update(self, statistic: np.ndarray) -> np.ndarray:
        """Add one step's statistic; returns the mask of *new* alarms."""
        self.score = np.maximum(0.0, self.score + np.asarray(statistic) - self.allowance)
        fresh = ~self.alarm & (self.score > self.threshold)
        self.alarm |= fresh
        return fresh


class NavigationFilter:
    """GNSS + odometry fusion with the integrity monitor (component-first ``(3, B)`` arrays).

    Each step: predict with the odometry, ``x⁻ = x̂ + v_odo Δt``; the GNSS innovation
    ``r = g − x⁻``; the integrity statistic ``z = Σ_axis (r_a / σ_a)²`` normalised by its
    clean mean (χ² with 3 degrees of freedom, inflated by the filter's own error); while
    GNSS is trusted ``x̂ = x⁻ + k r``, after an alarm ``x̂ = x⁻`` (dead reckoning only).

    Protection level (:meth:`protection_level`, as RAIM/SBAS publish one): a spoofer that
    stays under the CUSUM's allowance can still move ``x̂``, but not the odometry, so the
    filter also keeps a pure dead-reckoning track ``x_dr`` from the first fix. The error of
    ``x̂`` is then at most ``|x̂ − x_dr|`` plus the dead-reckoning error, whose standard
    deviation per axis after ``t`` seconds is ``√(σ0² + q² t³ / 3 + σ_odo² Δt t)`` (the first
    fix's noise, the integrated bias random walk of intensity ``q`` and the integrated white
    odometry noise): the level is ``|x̂ − x_dr| + K`` times that (``K`` =
    :data:`PROTECTION_LEVEL_K`, an integrity risk of about 10⁻⁷ per axis).
    """

    def __init__(self, model: SensorModel, num_envs: int, dt: float) -> None:
        self.model, self.dt = model, float(dt)
        b = num_envs
        self.estimate = np.zeros((3, b))
        self.previous_true = np.zeros((3, b))
        self.bias = np.zeros((3, b))
        self.steps = np.zeros(b, dtype=np.int64)
        self.alarm_step = np.full(b, -1, dtype=np.int64)
        self.innovation = np.zeros((3, b))
        k = model.fusion_gain
        # Clean mean of z: the innovation is fix noise plus the estimate's own error, whose
        # stationary variance under the gain k is k/(2 − k) of the fix noise (white-noise
        # approximation; the odometry adds a little, measured in the tests).
        self.clean_mean = 3.0 * (1.0 + k / (2.0 - k))
        self.cusum = CusumTest(b, model.integrity_drift, model.integrity_threshold)
        self.dead_reckoning = np.zeros((3, b))

    def reset(self, mask: np.ndarray, true_position: np.ndarray, fix: np.ndarray) -> None:
        """Episodes in ``mask`` start from their first fix, bias zero, monitor cleared."""
        self.estimate[:, mask] = fix[:, mask]
        self.dead_reckoning[:, mask] = fix[:, mask]
        self.previous_true[:, mask] = true_position[:, mask]
        self.bias[:, mask] = 0.0
        self.steps[mask] = 0
        self.alarm_step[mask] = -1
        self.innovation[:, mask] = 0.0
        self.cusum.reset(mask)

    def update(self, true_position: np.ndarray, fix: np.ndarray, rng: EnvStreams) -> np.ndarray:
        """One step: the odometry from the true motion, then fusion and integrity.

        Args:
            true_position: ``(3, B)`` true positions now.
            fix: ``(3, B)`` the GNSS fixes now (noise and any spoofing included).
            rng: the envs' sensor streams.

        Returns:
            ``(3, B)`` the believed positions.
        """
        m, dt = self.model, self.dt
        walk, white = rng.standard_normal((2, 3)).transpose(1, 2, 0)  # (3, B) each
        self.bias = self.bias + m.odometry_bias_walk * math.sqrt(dt) * walk
        true_velocity = (true_position - self.previous_true) / dt
        odometry = true_velocity + self.bias + m.odometry_noise * white
        self.previous_true = true_position.copy()
        predicted = self.estimate + odometry * dt
        self.dead_reckoning = self.dead_reckoning + odometry * dt
        self.innovation = fix - predicted
        self.steps += 1
        trusted = self.alarm_step < 0
        if m.integrity:
            z = ((self.innovation / m.gnss_sigma) ** 2).sum(axis=0) / self.clean_mean - 1.0
            fresh = self.cusum.update(np.where(trusted, z, 0.0))
            self.alarm_step[fresh] = self.steps[fresh]
            trusted = self.alarm_step < 0
        self.estimate = np.where(trusted, predicted + m.fusion_gain * self.innovation, predicted)
        return self.estimate

    def protection_level(self) -> np.ndarray:
        """``(B,)`` the bound on the believed position's error (m; see the class docstring)."""
        m = self.model
        t = self.steps * self.dt
        sigma0 = max(m.gnss_noise, m.gnss_vertical_noise)
        variance = (
            sigma0**2 + m.odometry_bias_walk**2 * t**3 / 3.0 + m.odometry_noise**2 * self.dt * t
        )
        offset = self.estimate - self.dead_reckoning
        return np.sqrt((offset * offset).sum(axis=0)) + PROTECTION_LEVEL_K * np.sqrt(variance)


class Wind:
    """First-order Gauss–Markov gust per axis (``(3, B)``), stationary from the reset on."""

    def __init__(self, model: SensorModel, num_envs: int, dt: float) -> None:
        self.decay = math.exp(-dt / model.wind_time)
        self.sigma = np.array([[model.wind_gust], [model.wind_gust], [0.5 * model.wind_gust]])
        self.velocity = np.zeros((3, num_envs))

    def reset(self, mask: np.ndarray, rng: EnvStreams) -> None:
        rows = np.flatnonzero(mask)
        self.velocity[:, rows] = self.sigma * rng.standard_normal((3,), rows).T

    def step(self, rng: EnvStreams) -> np.ndarray:
        """Advance one step; returns the ``(3, B)`` wind velocity over it."""
        kick = math.sqrt(1.0 - self.decay**2) * self.sigma
        self.velocity = self.decay * self.velocity + kick * rng.standard_normal((3,)).T
        return self.velocity
