"""Plausibility check on reported intruder tracks (the surveillance channel: docs/safety.md).

:class:`TrackPlausibility` is a :class:`~skyshield.envs.surveillance.TrackCheck`: pass it to
a rollout or an environment as ``track_check=`` and it screens every report before the flow
field, the observation and the run-time monitor see it.

* **Kinematic consistency** (every scenario): a message is rejected when its position is
  farther than ``position_tolerance + ½ · max_acceleration · τ²`` from the slot's last
  accepted report moved by the mean of the two reported velocities over the τ seconds
  between them (the trapezoid rule), or when it reports a speed above ``max_speed``.
* **Velocity against differenced positions** (every scenario): each slot's stream of
  received reports is integrated (its reported velocities, the trapezoid rule) over windows
  of up to ``window`` reports and compared with the positions they connect. Where the two
  disagree by more than ``position_tolerance`` plus ``½ · max_acceleration · τ²`` summed over
  the window's intervals, the stream is distrusted: that message and the next ``window``
  ones are rejected, and a new window starts. A stream whose velocities are wrong but whose
  positions are true (a velocity spoof) fails within a few reports where a single interval's
  tolerance passes it (tested: velocities rotated 90° at 1.5 m/s, reports every 0.5 s: the
  third report is rejected, and every one after it while the spoof lasts); a real intruder
  inside ``max_acceleration`` never fails it.
* A rejected track coasts on its last accepted report (the monitor's reachable set grows
  from there with the report's age). After ``reacquire`` consecutive rejections the next
  message is accepted as a fresh track only where it is inside the set the intruder can
  reach from that report (within ``position_tolerance + max_speed · τ``): a real intruder
  is never lost for good, and a track that jumped is not silently reacquired. A new track is
  accepted (there is no history to test it against).
* **Onboard cross-check** (where the scenario has a short-range sensor, ``realistic``): the
  sensor is trusted over the reports within its range. A track with a detection within
  ``match_tolerance`` is confirmed and placed at the detection; a detection that no track
  explains is an intruder whose report is off (an offset track), and the nearest unconfirmed
  track is moved onto it; a track still unexplained well inside the sensor's coverage
  (``coverage`` × range − ``suppress_margin``) has nothing there (a ghost) and is
  suppressed. A moved track, and a confirmed one whose reported velocity differs from the
  sensor's by more than ``velocity_tolerance``, takes the sensor's velocity (its detections
  differenced over ``velocity_window`` steps) where the sensor has one.

What it trusts: the onboard sensor, and the physics bounds ``max_speed`` and
``max_acceleration`` (stated assumptions on the traffic). What it cannot do: refute a report
outside the sensor's coverage that stays within the kinematic bounds — an attacker who ramps
slowly far from the UAV goes unseen until the UAV is close (docs/safety.md).
"""

from __future__ import annotations

import math

import numpy as np

from skyshield.envs.surveillance import PARKED, Messages, Tracks
from skyshield.errors import ConfigError


class TrackPlausibility:
    """Args:
    position_tolerance: metres a message may sit from its track's prediction (noise,
        latency; the kinematic bound is added).
    max_speed: the fastest plausible intruder (m/s).
    max_acceleration: the largest plausible intruder acceleration (m/s²).
    reacquire: consecutive rejections after which a message inside the reachable set of
        the last accepted report starts a fresh track.
    window: received reports over which reported velocities are checked against the
        positions they connect (and the reports rejected after a failed window).
    dt: the simulator's step (s): the check is called once a step.
    match_tolerance: metres between a track and a detection that confirm each other.
    coverage: fraction of the onboard sensor's range inside which it is trusted.
    suppress_margin: a refuted track with no detection to take is suppressed only this many
        metres inside the coverage (a real intruder whose track is off by its extrapolation
        error may sit just outside the sensor's range; it must not be erased).
    velocity_window: steps over which the sensor's detections are differenced.
    velocity_tolerance: m/s between a reported and a sensed velocity that agree.
    """

    def __init__(
        self,
        position_tolerance: float = 0.5,
        max_speed: float = 3.0,
        max_acceleration: float = 5.0,
        reacquire: int = 5,
        match_tolerance: float = 0.4,
        coverage: float = 0.9,
        suppress_margin: float = 1.0,
        velocity_window: int = 5,
        velocity_tolerance: float = 0.3,
        window: int = 8,
        dt: float = 0.1,
    ) -> None:
        for label, value in (
            ("position_tolerance", position_tolerance),
            ("max_speed", max_speed),
            ("max_acceleration", max_acceleration),
            ("match_tolerance", match_tolerance),
            ("velocity_tolerance", velocity_tolerance),
        ):
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"track check {label} must be positive, got {value}")
        if reacquire < 1 or not 0 < coverage <= 1:
            raise ConfigError("track check reacquire must be ≥ 1 and coverage in (0, 1]")
        self.position_tolerance, self.max_speed = position_tolerance, max_speed
        self.max_acceleration, self.reacquire = max_acceleration, reacquire
        self.match_tolerance, self.coverage = match_tolerance, coverage
        self.suppress_margin = suppress_margin
        if velocity_window < 1 or window < 1:
            raise ConfigError("track check velocity_window and window must be ≥ 1")
        self.window, self.dt = window, dt
        # Per slot, since its window's first report: that report's position, the reported
        # velocities integrated since, their tolerance, the reports counted (−1: none yet),
        # the last report's time and velocity, and the reports still to reject.
        self.anchor: np.ndarray = np.zeros((0, 0, 3))
        self.integrated: np.ndarray = np.zeros((0, 0, 3))
        self.allowance: np.ndarray = np.zeros((0, 0))
        self.previous_time: np.ndarray = np.zeros((0, 0))
        self.previous_velocity: np.ndarray = np.zeros((0, 0, 3))
        self.counted: np.ndarray = np.zeros((0, 0), dtype=np.int64)
        self.distrust: np.ndarray = np.zeros((0, 0), dtype=np.int64)
        self.clock: np.ndarray = np.zeros(0)
        self.velocity_window, self.velocity_tolerance = velocity_window, velocity_tolerance
        self.streak: np.ndarray = np.zeros((0, 0), dtype=np.int64)
        self.seen: np.ndarray | None = None  # (W + 1, B, N, 3) the last detections
        self.seen_mask: np.ndarray | None = None  # (W + 1, B, N)

    def reset(self, mask: np.ndarray) -> None:
        if self.streak.shape[0] != mask.size:
            self.streak = np.zeros((mask.size, 0), dtype=np.int64)
            self.seen = self.seen_mask = None
        self.streak[mask] = 0
        if self.counted.shape[:1] == mask.shape:
            self.counted[mask] = -1  # no window yet: the next report starts one
            self.distrust[mask] = 0
            self.clock[mask] = 0.0
        if self.seen_mask is not None:
            self.seen_mask[:, mask] = False

    def _sensed_velocity(
        self, detections: np.ndarray, detected: np.ndarray, dt: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(B, N, 3)`` velocities from the detections ``velocity_window`` steps apart, and
        the mask where both ends were seen."""
        w = self.velocity_window
        if self.seen is None or self.seen_mask is None or self.seen.shape[1:] != detections.shape:
            self.seen = np.zeros((w + 1, *detections.shape))
            self.seen_mask = np.zeros((w + 1, *detected.shape), dtype=bool)
        self.seen = np.roll(self.seen, 1, axis=0)
        self.seen_mask = np.roll(self.seen_mask, 1, axis=0)
        self.seen[0], self.seen_mask[0] = detections, detected
        valid = self.seen_mask[0] & self.seen_mask[w]
        return (self.seen[0] - self.seen[w]) / (w * dt), valid

    def screen(self, last: Messages, messages: Messages, since: np.ndarray) -> np.ndarray:
        """The ``(B, M)`` mask of messages consistent with each slot's last accepted one
        (``last``; ``last.sent`` marks the slots that have one), ``since`` seconds apart."""
        if self.streak.shape != messages.sent.shape:
            self.streak = np.zeros(messages.sent.shape, dtype=np.int64)
        if self.counted.shape != messages.sent.shape:
            shape = messages.sent.shape
            self.anchor, self.integrated = np.zeros((*shape, 3)), np.zeros((*shape, 3))
            self.allowance, self.previous_time = np.zeros(shape), np.zeros(shape)
            self.previous_velocity = np.zeros((*shape, 3))
            self.counted = np.full(shape, -1, dtype=np.int64)
            self.distrust = np.zeros(shape, dtype=np.int64)
            self.clock = np.zeros(shape[0])
        self.clock += self.dt
        moved = 0.5 * (last.velocity + messages.velocity) * since[:, :, None]
        jump = np.linalg.norm(messages.position - last.position - moved, axis=2)
        tolerance = self.position_tolerance + 0.5 * self.max_acceleration * since**2
        speed = np.linalg.norm(messages.velocity, axis=2)
        parked = (messages.position >= 0.5 * PARKED).any(axis=2)
        received = messages.sent & ~parked
        trusted = self._stream(messages, received)
        consistent = (jump <= tolerance) & (speed <= self.max_speed)
        reachable = np.linalg.norm(messages.position - last.position, axis=2) <= (
            self.position_tolerance + self.max_speed * since
        )
        fresh = ~last.sent | ((self.streak >= self.reacquire) & reachable)
        accept = parked | ((fresh | consistent) & trusted)
        # Consecutive rejected messages: a step that carries none leaves the count as it is.
        self.streak = np.where(messages.sent, np.where(accept, 0, self.streak + 1), self.streak)
        return accept

    def _stream(self, messages: Messages, received: np.ndarray) -> np.ndarray:
        """``(B, M)`` whether each slot's stream of received reports is trusted this step
        (the window of the module docstring); advances the windows."""
        valid_at = self.clock[:, None] - messages.age
        interval = valid_at - self.previous_time
        step = 0.5 * (self.previous_velocity + messages.velocity) * interval[:, :, None]
        allowance = 0.5 * self.max_acceleration * interval**2
        drift = messages.position - self.anchor - self.integrated - step
        going = received & (self.counted >= 0)
        fails = going & (
            np.linalg.norm(drift, axis=2) > self.position_tolerance + self.allowance + allowance
        )
        self.integrated[going] += step[going]
        self.allowance[going] += allowance[going]
        self.counted[going] += 1
        self.distrust = np.where(
            fails,
            self.window + 1,
            np.where(received, np.maximum(self.distrust - 1, 0), self.distrust),
        )
        restart = received & ((self.counted < 0) | fails | (self.counted >= self.window))
        self.anchor[restart] = messages.position[restart]
        self.integrated[restart] = 0.0
        self.allowance[restart] = 0.0
        self.counted[restart] = 0
        self.previous_time[received] = valid_at[received]
        self.previous_velocity[received] = messages.velocity[received]
        return ~(received & (self.distrust > 0))

    def cross_check(
        self,
        tracks: Tracks,
        detections: np.ndarray,
        detected: np.ndarray,
        own_position: np.ndarray,
        detection_range: float,
        dt: float = 0.1,
    ) -> Tracks:
        """Tracks within the sensor's coverage, confirmed, moved or suppressed (see above)."""
        position, velocity = tracks.position.copy(), tracks.velocity.copy()
        b, m = position.shape[:2]
        rows = np.arange(b)
        sensed, sensed_ok = self._sensed_velocity(detections, detected, dt)
        reach = np.linalg.norm(position - own_position[:, None, :], axis=2)
        deep = tracks.known & (reach <= self.coverage * detection_range - self.suppress_margin)
        # Distance from every track to every detection: (B, M, N).
        gap = np.linalg.norm(position[:, :, None, :] - detections[:, None, :, :], axis=3)
        gap = np.where(detected[:, None, :] & tracks.known[:, :, None], gap, np.inf)
        # 1. Confirmed: a detection within the tolerance, one track per detection (the
        #    closest pairs first); the track is placed there.
        n = detected.shape[1]
        confirmed = np.zeros((b, m), dtype=bool)
        claimed = np.zeros((b, n), dtype=bool)  # detections explained by a track
        pairs = gap.copy()
        for _ in range(min(m, n)):
            flat = pairs.reshape(b, -1).argmin(axis=1)
            j, k = np.divmod(flat, n)
            hit = pairs[rows, j, k] <= self.match_tolerance
            position[rows[hit], j[hit]] = detections[rows[hit], k[hit]]
            disagree = np.linalg.norm(velocity[rows, j] - sensed[rows, k], axis=1)
            fix = hit & sensed_ok[rows, k] & (disagree > self.velocity_tolerance)
            velocity[rows[fix], j[fix]] = sensed[rows[fix], k[fix]]
            confirmed[rows[hit], j[hit]] = True
            claimed[rows[hit], k[hit]] = True
            pairs[rows[hit], j[hit], :] = np.inf
            pairs[rows[hit], :, k[hit]] = np.inf
        # 2. Every other detection is an intruder whose report is off (an offset track): the
        #    nearest unconfirmed track is moved onto it.
        free = tracks.known & ~confirmed
        for k in range(n):
            todo = detected[:, k] & ~claimed[:, k]
            choice = np.where(free, gap[:, :, k], np.inf)
            pick = choice.argmin(axis=1)
            take = todo & np.isfinite(choice[rows, pick])
            position[rows[take], pick[take]] = detections[take, k]
            known_velocity = take & sensed_ok[:, k]
            velocity[rows[known_velocity], pick[known_velocity]] = sensed[known_velocity, k]
            free[rows[take], pick[take]] = False
        # 3. A track left unexplained well inside the coverage has nothing there: a ghost.
        gone = free & deep
        position[gone] = PARKED
        velocity[gone] = 0.0
        return Tracks(position, velocity, tracks.known)

    def __repr__(self) -> str:
        return "TrackPlausibility()"
