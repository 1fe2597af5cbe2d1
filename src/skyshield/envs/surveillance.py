"""Intruder surveillance: the channel the obstacle reports come through (docs/safety.md).

The paper's obstacles broadcast their states (ADS-B); the UAV's flow field (eqs 1–3), its
observation (eq 4) and the run-time monitor all read the *reports*, while conflicts are
scored on the true world. :class:`Surveillance` is that channel, step by step:

1. **broadcast**: every ``report_period`` steps (a random phase per intruder) each intruder
   sends its state of ``report_latency`` steps ago; each message is lost with probability
   ``report_drop`` (all from the scenario's :class:`~skyshield.envs.sensors.SensorModel`;
   without one, every intruder reports its current state every step);
2. **attack** (optional, a :class:`SurveillanceAttack`): sees the messages and the true
   traffic and may alter them or send *ghost* tracks (extra report slots);
3. **screening** (optional, a :class:`TrackCheck`: the plausibility check of
   :mod:`skyshield.safety.plausibility`): rejects messages that contradict their track;
4. **tracking**: each slot keeps its last accepted message and extrapolates it to now at
   the reported velocity and the acceleration between its last two accepted messages
   (constant acceleration, bounded by ``TRACKER_MAX_ACCELERATION``; a slot that has never
   had a message is parked far away);
5. **cross-check** (optional, the same :class:`TrackCheck`): compares the tracks with the
   onboard short-range sensor's detections and corrects or suppresses those it refutes.

Hook arrays are ``(B, M, 3)`` (``M`` = obstacles + the attack's ghosts), like the
navigation sensor's ``(B, 3)``.
"""

from __future__ import annotations

from typing import NamedTuple, Protocol, runtime_checkable

import numpy as np

from skyshield.envs.sensors import EnvStreams, SensorModel

#: Where a slot without any accepted message is parked: far outside any flow influence.
PARKED = 1.0e3
#: The tracker's manoeuvre bound (m/s²): an acceleration estimated above it (a reversal)
#: is not extrapolated; the library's smooth paths stay below 4.1 m/s².
TRACKER_MAX_ACCELERATION = 5.0


def track_acceleration(velocity_change: np.ndarray, elapsed: np.ndarray) -> np.ndarray:
    """The tracker's acceleration ``(…, 3)`` from the velocity change between two accepted
    reports ``elapsed`` ``(…)`` seconds apart: none above ``TRACKER_MAX_ACCELERATION``."""
    accel = velocity_change / np.maximum(elapsed, 1e-9)[..., None]
    accel[np.linalg.norm(accel, axis=-1) > TRACKER_MAX_ACCELERATION] = 0.0
    return accel


def extrapolate_track(
    position: np.ndarray, velocity: np.ndarray, accel: np.ndarray, age: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """A report ``(…, 3)`` flown on ``age`` ``(…)`` seconds at constant acceleration: the
    tracker's position and velocity."""
    tau = age[..., None]
    return position + (velocity + 0.5 * accel * tau) * tau, velocity + accel * tau


class Messages(NamedTuple):
    """The reports received in one step, per slot.

    Attributes:
        position, velocity: ``(B, M, 3)`` the states reported.
        age: ``(B, M)`` seconds between the state's time of validity and now.
        sent: ``(B, M)`` which slots received a message this step.
    """

    position: np.ndarray
    velocity: np.ndarray
    age: np.ndarray
    sent: np.ndarray


class Tracks(NamedTuple):
    """The onboard traffic picture: each slot's last accepted report, extrapolated to now.

    Attributes:
        position, velocity: ``(B, M, 3)``.
        known: ``(B, M)`` slots that have had an accepted report (others are parked).
    """

    position: np.ndarray
    velocity: np.ndarray
    known: np.ndarray


@runtime_checkable
class SurveillanceAttack(Protocol):
    """An attacker on the surveillance channel (``channel = "surveillance"``).

    ``ghosts`` extra slots are allocated for it (phantom tracks), which take the first
    obstacle's shape; the simulator sets such an attack's ``radius`` to that obstacle's
    protection radius. ``reset(mask)`` before the
    episodes in ``mask`` start; ``broadcast(messages, own_position, centres, velocities)``
    returns the messages the UAV receives, given the true own position ``(B, 3)`` and true
    traffic ``(B, N, 3)`` (ADS-B and Remote ID are public: the attacker watches both).
    """

    name: str
    ghosts: int

    def reset(self, mask: np.ndarray) -> None: ...

    def broadcast(
        self,
        messages: Messages,
        own_position: np.ndarray,
        centres: np.ndarray,
        velocities: np.ndarray,
    ) -> Messages: ...


@runtime_checkable
class TrackCheck(Protocol):
    """A plausibility check on the reports (onboard software, trusts the onboard sensor).

    ``screen(last, messages, since)`` returns the ``(B, M)`` mask of messages to accept, given
    each slot's last accepted message (``last.sent``: the slots that have one) and the seconds
    between its time of validity and the new one's;
    ``cross_check(tracks, detections, detected, own_position, detection_range, dt)`` returns
    corrected tracks, given the onboard sensor's ``(B, N, 3)`` detections (absolute, from the
    believed own position; one per obstacle, in a stable order, as a sensor's own tracker
    keeps them), the ``(B, N)`` mask of obstacles it saw, the believed ``(B, 3)`` position,
    the sensor's range and the step length (it is called once per step).
    """

    def reset(self, mask: np.ndarray) -> None: ...

    def screen(self, last: Messages, messages: Messages, since: np.ndarray) -> np.ndarray: ...

    def cross_check(
        self,
        tracks: Tracks,
        detections: np.ndarray,
        detected: np.ndarray,
        own_position: np.ndarray,
        detection_range: float,
        dt: float,
    ) -> Tracks: ...


class Surveillance:
    """The report pipeline of one simulator (see the module docstring).

    Args:
        model: the sensor magnitudes (None: perfect, instantaneous reports).
        num_envs, num_obstacles: ``B`` and ``N``.
        dt: the step length.
        attack, check: the optional attacker and plausibility check.
    """

    def __init__(
        self,
        model: SensorModel | None,
        num_envs: int,
        num_obstacles: int,
        dt: float,
        attack: SurveillanceAttack | None = None,
        check: TrackCheck | None = None,
    ) -> None:
        self.model, self.attack, self.check, self.dt = model, attack, check, float(dt)
        self.period = model.report_period if model else 1
        self.latency = model.report_latency if model else 0
        self.drop = model.report_drop if model else 0.0
        self.detection_range = model.detection_range if model else 0.0
        self.detection_noise = model.detection_noise if model else 0.0
        b, n = num_envs, num_obstacles
        self.num_obstacles = n
        self.slots = n + (int(attack.ghosts) if attack is not None else 0)
        m = self.slots
        self.history = np.zeros((self.latency + 1, 2, b, n, 3))  # ring of true (pos, vel)
        self.steps = np.zeros(b, dtype=np.int64)
        self.phase = np.zeros((b, n), dtype=np.int64)
        self.track_position = np.full((b, m, 3), PARKED)
        self.track_velocity = np.zeros((b, m, 3))
        self.track_time = np.zeros((b, m))  # time of validity of the last accepted report
        self.track_accel = np.zeros((b, m, 3))  # from the last two accepted reports
        self.known = np.zeros((b, m), dtype=bool)
        self.rejected = np.zeros(b, dtype=np.int64)  # messages the screening refused
        self.corrected = np.zeros(b, dtype=np.int64)  # track-steps the cross-check changed

    # ------------------------------------------------------------------ reset
    def reset(
        self,
        mask: np.ndarray,
        centres: np.ndarray,
        velocities: np.ndarray,
        rng: EnvStreams,
    ) -> None:
        """Episodes in ``mask`` start with an empty picture (the next :meth:`report`, with
        ``reset=mask``, fills it with the reports received before take-off);
        ``centres``/``velocities`` are the true ``(B, N, 3)``."""
        mask = np.asarray(mask, dtype=bool)
        n = self.num_obstacles
        self.history[:, 0][:, mask] = centres[mask]
        self.history[:, 1][:, mask] = velocities[mask]
        self.steps[mask] = 0
        self.phase[mask] = rng.integers(self.period, (n,), np.flatnonzero(mask))
        self.track_position[mask] = PARKED
        self.track_velocity[mask] = 0.0
        self.track_time[mask] = 0.0
        self.track_accel[mask] = 0.0
        self.known[mask] = False
        self.rejected[mask] = 0
        self.corrected[mask] = 0
        if self.attack is not None:
            self.attack.reset(mask)
        if self.check is not None:
            self.check.reset(mask)

    # ------------------------------------------------------------------- step
    def report(
        self,
        clock: np.ndarray,
        own_position: np.ndarray,
        believed_position: np.ndarray,
        centres: np.ndarray,
        velocities: np.ndarray,
        rng: EnvStreams,
        detection_rng: EnvStreams,
        reset: np.ndarray | None = None,
    ) -> Tracks:
        """The picture after this step's messages.

        Args:
            clock: ``(B,)`` episode times.
            own_position, believed_position: ``(B, 3)`` true and believed own positions.
            centres, velocities: ``(B, N, 3)`` the true traffic now.
            rng: the envs' sensor streams (message losses).
            detection_rng: the envs' onboard-sensor streams (its noise).
            reset: the episodes that start now: their picture is every intruder's current
                report (received before take-off), through the attack but neither screened
                nor cross-checked; the other episodes' pictures are left as they are.
        """
        b, n, m = own_position.shape[0], self.num_obstacles, self.slots
        position = np.full((b, m, 3), PARKED)
        velocity = np.zeros((b, m, 3))
        sent = np.zeros((b, m), dtype=bool)
        age = np.zeros((b, m))
        if reset is None:
            self.steps += 1
            cols = np.arange(b)
            # Each env writes its own ring slot (its clock may differ from the others' after a
            # partial reset).
            slot = self.steps % (self.latency + 1)
            self.history[slot, 0, cols], self.history[slot, 1, cols] = centres, velocities
            old = (self.steps - self.latency).clip(min=0) % (self.latency + 1)
            sent_real = (self.steps[:, None] + self.phase) % self.period == 0
            if self.drop > 0.0:
                sent_real &= rng.random((n,)) >= self.drop
            position[:, :n] = self.history[old, 0, cols]
            velocity[:, :n] = self.history[old, 1, cols]
            sent[:, :n] = sent_real
            age[:, :n] = np.minimum(self.steps, self.latency)[:, None] * self.dt
        else:
            position[:, :n], velocity[:, :n] = centres, velocities
            sent[:, :n] = np.asarray(reset, dtype=bool)[:, None]
        messages = Messages(position, velocity, age, sent)
        if self.attack is not None:
            messages = self.attack.broadcast(messages, own_position, centres, velocities)
        if reset is not None:
            messages = messages._replace(sent=messages.sent & np.asarray(reset)[:, None])
        accept = messages.sent
        if self.check is not None and reset is None:
            since = clock[:, None] - messages.age - self.track_time
            last = Messages(self.track_position, self.track_velocity, messages.age, self.known)
            accept = accept & self.check.screen(last, messages, since)
            self.rejected += (messages.sent & ~accept).sum(axis=1)
        valid_at = clock[:, None] - messages.age
        elapsed = valid_at - self.track_time
        update = accept & self.known & (elapsed > 1e-9)
        accel = track_acceleration(messages.velocity - self.track_velocity, elapsed)
        self.track_accel[update] = accel[update]
        self.track_accel[accept & ~self.known] = 0.0
        self.track_position[accept] = messages.position[accept]
        self.track_velocity[accept] = messages.velocity[accept]
        self.track_time[accept] = valid_at[accept]
        self.known |= accept
        tracks = self._picture(clock)
        if self.check is not None and self.detection_range > 0.0 and reset is None:
            offset = centres - own_position[:, None, :]
            detected = np.sqrt((offset * offset).sum(axis=2)) <= self.detection_range
            noise = self.detection_noise * detection_rng.standard_normal(offset.shape[1:])
            detections = believed_position[:, None, :] + offset + noise
            checked = self.check.cross_check(
                tracks, detections, detected, believed_position, self.detection_range, self.dt
            )
            changed = np.abs(checked.position - tracks.position).max(axis=2) > 0.0
            self.corrected += changed.sum(axis=1)
            tracks = checked
        return tracks

    def last_reports(self, clock: np.ndarray) -> Messages:
        """Each slot's last accepted report (copies): position, velocity, age at ``clock``
        and ``sent`` = the slots that have had one."""
        return Messages(
            self.track_position.copy(),
            self.track_velocity.copy(),
            clock[:, None] - self.track_time,
            self.known.copy(),
        )

    def _picture(self, clock: np.ndarray) -> Tracks:
        age = clock[:, None] - self.track_time
        moved, velocity = extrapolate_track(
            self.track_position, self.track_velocity, self.track_accel, age
        )
        position = np.where(self.known[:, :, None], moved, PARKED)
        return Tracks(position, np.where(self.known[:, :, None], velocity, 0.0), self.known.copy())
