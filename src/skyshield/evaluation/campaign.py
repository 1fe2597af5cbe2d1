"""Attack campaigns: the attack changes while the meta-policy keeps its state.

A campaign is a sequence of *segments*, each an attack cell (attack, ε, threat model), of one
of two kinds:

* **mission** — every segment lasts ``flights`` whole flights; ``replicas`` UAVs fly the
  mission side by side (one batch), each with its own sampler, which carries over from one
  flight to the next (:attr:`MetaPolicy.carry_over`);
* **flight** — every segment lasts ``steps`` steps *within* each flight (the last one to the
  end of the flight), and the campaign's ``flights`` flights repeat the pattern, the samplers
  again carrying over. GNSS spoofing acts on the position fix for a whole flight, so it only
  appears in missions.

Every method flies the same episodes: the arms of the ensemble alone (for the best fixed
member and the per-segment best member in hindsight), the ``adaptive`` meta-policy (fresh
sampler, default GLR-klUCB) and the ``calibrated`` DTS mixture of the paper. The attack of a
flight is seeded by the flight; the methods fly it side by side in one batch, so PGD's random
starts are drawn once for all their rows (not the same draws for each method). Per training seed
:func:`run_campaign` returns a :class:`CampaignRun`; :func:`campaign_summary` turns runs into
``campaign.json``::

    adaptive_reward, calibrated_reward, best_fixed_reward, segment_best_reward,
    segment_best_fraction, per_segment, regret, recovery, ...

Campaign files are TOML (built-in ones: :data:`BUILTIN_CAMPAIGNS`)::

    name = "clean-pgd-clean"
    kind = "flight"
    flights = 6
    replicas = 30
    [[segment]]
    attack = "none"
    steps = 40
    [[segment]]
    attack = "pgd"
    eps = 2.0
    threat_model = "white-box"
    steps = 40
    [[segment]]
    attack = "none"
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from skyshield.attacks import (
    OBSERVATION_ATTACKS,
    THREAT_MODELS,
    attack_channel,
    check_attack_name,
    make_sensor,
)
from skyshield.errors import ConfigError
from skyshield.evaluation.harness import attacked_policy
from skyshield.policies import (
    PolicyBlocks,
    PolicyWrapper,
    check_observation_batch,
    policy_hooks,
)
from skyshield.rollout import rollout

KINDS = ("mission", "flight")
BUILTIN_CAMPAIGNS = ("paper-grid", "clean-pgd-clean", "threat-switch")
#: Seed of the first episode of a campaign (disjoint from training, evaluation, calibration).
CAMPAIGN_SEED = 3_000_000


@dataclass(frozen=True)
class Segment:
    """One attack cell of a campaign; ``flights`` (mission) or ``steps`` (flight) long."""

    attack: str = "none"
    eps: float = 0.0
    threat_model: str = "white-box"
    pgd_steps: int = 50
    flights: int | None = None
    steps: int | None = None

    @property
    def channel(self) -> str:
        return attack_channel(self.attack)

    @property
    def label(self) -> str:
        if self.channel == "none":
            return "clean"
        if self.channel == "position":
            return self.attack
        return f"{self.attack} ε={self.eps:g} {self.threat_model}"


@dataclass(frozen=True)
class Campaign:
    """A named sequence of segments (see the module docstring)."""

    name: str
    segments: tuple[Segment, ...]
    kind: str = "mission"
    flights: int = 1
    replicas: int = 30
    scenario: str = "test"
    seed: int = CAMPAIGN_SEED
    description: str = ""

    @property
    def total_flights(self) -> int:
        if self.kind == "mission":
            return sum(int(s.flights or 0) for s in self.segments)
        return self.flights

    def flight_segment(self) -> np.ndarray:
        """Mission: the segment of every flight."""
        return np.repeat(np.arange(len(self.segments)), [s.flights or 0 for s in self.segments])

    def phase_starts(self) -> list[int]:
        """Flight kind: the step at which each segment starts."""
        starts, at = [], 0
        for s in self.segments:
            starts.append(at)
            at += int(s.steps or 0)
        return starts

    def segment_at(self, flight: int, step: int) -> int:
        """The segment in force at ``step`` of ``flight``."""
        if self.kind == "mission":
            return int(self.flight_segment()[flight])
        return int(np.searchsorted(self.phase_starts(), step, side="right") - 1)


def _field(table: Mapping[str, Any], key: str, kind: type, default: Any, where: str) -> Any:
    value = table.get(key, default)
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if (value is not None and not isinstance(value, kind)) or isinstance(value, bool):
        raise ConfigError(f"{where}: {key} must be a {kind.__name__}, got {value!r}")
    return value


def parse_campaign(data: Mapping[str, Any], where: str = "campaign") -> Campaign:
    """A :class:`Campaign` from a parsed TOML table (ConfigError on anything wrong)."""
    known = {"name", "kind", "flights", "replicas", "scenario", "seed", "description", "segment"}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(unknown)}")
    kind = _field(data, "kind", str, "mission", where)
    if kind not in KINDS:
        raise ConfigError(f"{where}: kind must be one of {', '.join(KINDS)}, got {kind!r}")
    tables = data.get("segment")
    if not isinstance(tables, list) or not tables:
        raise ConfigError(f"{where}: needs at least one [[segment]]")
    segments = []
    seg_keys = {"attack", "eps", "threat_model", "pgd_steps", "flights", "steps"}
    for i, table in enumerate(tables):
        at = f"{where}, segment {i + 1}"
        if not isinstance(table, Mapping):
            raise ConfigError(f"{at}: must be a table")
        unknown = sorted(set(table) - seg_keys)
        if unknown:
            raise ConfigError(f"{at}: unknown key(s) {', '.join(unknown)}")
        seg = Segment(
            attack=_field(table, "attack", str, "none", at),
            eps=_field(table, "eps", float, 0.0, at),
            threat_model=_field(table, "threat_model", str, "white-box", at),
            pgd_steps=_field(table, "pgd_steps", int, 50, at),
            flights=_field(table, "flights", int, None, at),
            steps=_field(table, "steps", int, None, at),
        )
        check_attack_name(seg.attack)
        if seg.channel == "observation":
            if seg.threat_model not in THREAT_MODELS:
                raise ConfigError(
                    f"{at}: threat_model must be one of {', '.join(THREAT_MODELS)}, "
                    f"got {seg.threat_model!r}"
                )
            if not (math.isfinite(seg.eps) and seg.eps > 0):
                raise ConfigError(f"{at}: an observation attack needs eps > 0, got {seg.eps}")
            if seg.pgd_steps < 1:
                raise ConfigError(f"{at}: pgd_steps must be ≥ 1")
        if kind == "mission":
            if seg.steps is not None or seg.flights is None or seg.flights < 1:
                raise ConfigError(f"{at}: a mission segment needs flights ≥ 1 (and no steps)")
        else:
            if seg.flights is not None:
                raise ConfigError(f"{at}: a flight segment has steps, not flights")
            last = i == len(tables) - 1
            if (seg.steps is None and not last) or (seg.steps is not None and seg.steps < 1):
                raise ConfigError(f"{at}: needs steps ≥ 1 (only the last may run to the end)")
            if seg.channel == "position":
                raise ConfigError(f"{at}: GNSS spoofing lasts whole flights: use a mission")
        segments.append(seg)
    campaign = Campaign(
        name=_field(data, "name", str, "campaign", where),
        segments=tuple(segments),
        kind=kind,
        flights=_field(data, "flights", int, 1, where),
        replicas=_field(data, "replicas", int, 30, where),
        scenario=_field(data, "scenario", str, "test", where),
        seed=_field(data, "seed", int, CAMPAIGN_SEED, where),
        description=_field(data, "description", str, "", where),
    )
    if campaign.flights < 1 or campaign.replicas < 1 or campaign.seed < 0:
        raise ConfigError(f"{where}: flights and replicas must be ≥ 1 and seed ≥ 0")
    if kind == "mission" and "flights" in data:
        raise ConfigError(f"{where}: a mission's length is its segments' flights")
    if len(segments) < 2:
        raise ConfigError(f"{where}: a campaign needs at least two segments (one change)")
    return campaign


def with_overrides(campaign: Campaign, replicas: int = 0, pgd_steps: int | None = None) -> Campaign:
    """``campaign`` with ``replicas`` UAVs (0: its own) and every PGD segment at
    ``pgd_steps`` steps (None: each segment's own): a reproduction's evaluation settings."""
    from dataclasses import replace

    segments = tuple(
        replace(s, pgd_steps=pgd_steps) if pgd_steps is not None else s for s in campaign.segments
    )
    return replace(campaign, segments=segments, replicas=replicas or campaign.replicas)


def load_campaign(name_or_path: str | Path) -> Campaign:
    """A built-in campaign by name (:data:`BUILTIN_CAMPAIGNS`) or a TOML file."""
    text: str
    where = str(name_or_path)
    if str(name_or_path) in BUILTIN_CAMPAIGNS:
        resource = resources.files("skyshield") / "campaigns" / f"{name_or_path}.toml"
        text = resource.read_text(encoding="utf-8")
    else:
        path = Path(name_or_path)
        if not path.is_file():
            raise ConfigError(
                f"no campaign {where!r}: not a file, nor one of {', '.join(BUILTIN_CAMPAIGNS)}"
            )
        text = path.read_text(encoding="utf-8")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{where}: not valid TOML ({exc})") from None
    return parse_campaign(data, where)


# ------------------------------------------------------------------- flying
class PhasedPolicy(PolicyWrapper):
    """One flight of a ``flight`` campaign: ``phases[i]`` flies from step ``starts[i]``.

    Every phase wraps the same ``base`` policy (attacked or not), which is reset once per
    flight and given the onboard feedback directly.
    """

    def __init__(self, base, phases: Sequence, starts: Sequence[int]) -> None:
        super().__init__(base)
        self.phases, self.starts = list(phases), list(starts)
        self._phase_live = [h for h in (policy_hooks(p).set_live for p in self.phases) if h]
        self.step = 0

    @property
    def base(self) -> Any:
        return self.policy

    def phase_at(self, step: int) -> int:
        return int(np.searchsorted(self.starts, step, side="right") - 1)

    def reset(self, num_envs: int) -> None:
        self.step = 0
        super().reset(num_envs)

    def set_live(self, live: np.ndarray) -> None:
        for hook in self._phase_live:  # each phase wraps the base: they pass it on
            hook(live)

    def predict(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        check_observation_batch(obs)
        action = self.phases[self.phase_at(self.step)].predict(obs, deterministic)
        self.step += 1
        return action


def _attacked(policy, segment: Segment, seed: int, surrogate):
    if segment.channel != "observation":
        return policy
    attack = OBSERVATION_ATTACKS[segment.attack](
        segment.eps, seed=seed, **({"steps": segment.pgd_steps} if segment.attack == "pgd" else {})
    )
    return attacked_policy(policy, attack, segment.threat_model, surrogate)


@dataclass
class CampaignRun:
    """One training seed's campaign: every method's rewards, the meta-policies' decisions."""

    campaign: Campaign
    methods: list[str]
    flight_rewards: dict[str, np.ndarray]  # (F, R) total reward per flight and replica
    segment_rewards: dict[str, np.ndarray]  # (S, R) mean reward per segment (flight kind:
    # the segment's reward summed over its steps, averaged over flights)
    conflict_free: dict[str, np.ndarray]  # (F, R)
    decisions: dict[str, list[tuple[int, np.ndarray, np.ndarray, np.ndarray]]] = field(
        default_factory=dict
    )  # meta method → (flight, envs, clock, arm) per decision batch
    arm_names: list[str] = field(default_factory=list)
    adaptive_signal: str = ""  # what the adaptive meta-policy listened to
    # adaptive meta-policy with a condition table → (flight, envs, clock, condition)
    detected: dict[str, list[tuple[int, np.ndarray, np.ndarray, np.ndarray]]] = field(
        default_factory=dict
    )


def run_campaign(
    campaign: Campaign,
    reference,
    members: Sequence,
    posterior: Mapping[str, Any] | None,
    *,
    sampler: str = "glr-klucb",
    sampler_params: Mapping[str, Any] | None = None,
    switch_every: int = 10,
    seed: int = 0,
    adaptive_options: Mapping[str, Any] | None = None,
    only: Sequence[str] | None = None,
    progress: bool = False,
) -> CampaignRun:
    """Fly ``campaign`` with every arm alone, the adaptive and the calibrated meta-policy.

    ``posterior`` is the calibrated DTS state (``calibration.json``'s ``posteriors.dts``);
    None leaves the calibrated mixture out. The adaptive sampler's ``horizon`` defaults to
    the decisions the campaign holds per UAV; ``adaptive_options`` are further
    :class:`MetaPolicy` arguments of the adaptive meta-policy (e.g. ``reward_scale``).
    ``only`` flies a subset of the methods (a run that cannot be summarised: for studies).
    """
    from skyshield.envs.scenarios import get_scenario
    from skyshield.meta.policy import MetaPolicy
    from skyshield.meta.registry import (
        SAMPLERS,
        check_sampler_name,
        make_sampler,
        sampler_from_state,
    )

    arms = [reference, *members]
    scenario = get_scenario(campaign.scenario)
    flights, replicas = campaign.total_flights, campaign.replicas
    decisions_per_flight = math.ceil(scenario.max_steps / switch_every)
    check_sampler_name(sampler)
    horizon = {"horizon": flights * decisions_per_flight}
    params = {
        **{k: v for k, v in horizon.items() if k in SAMPLERS[sampler].parameters()},
        **dict(sampler_params or {}),
    }
    policies: dict[str, Any] = {a.name: a for a in arms}
    adaptive = MetaPolicy(
        reference,
        members,
        make_sampler(sampler, len(arms), seed=seed, **params),
        mode="adaptive",
        switch_every=switch_every,
        seed=seed,
        **dict(adaptive_options or {}),
    )
    policies["adaptive"] = adaptive
    if posterior is not None:
        policies["calibrated"] = MetaPolicy(
            reference,
            members,
            sampler_from_state(dict(posterior)),
            mode="calibrated",
            switch_every=switch_every,
            seed=seed,
        )
    if only is not None:
        policies = {k: v for k, v in policies.items() if k in only}
    segment_of_flight = campaign.flight_segment() if campaign.kind == "mission" else None
    starts = campaign.phase_starts()
    num_segments = len(campaign.segments)
    signal = (
        "input-consistency detector + condition table"
        if adaptive.conditions is not None
        else f"onboard feedback, {sampler}"
    )
    run = CampaignRun(campaign, list(policies), {}, {}, {}, {}, [a.name for a in arms], signal)
    names = list(policies)
    rewards = {n: np.zeros((flights, replicas)) for n in names}
    safe = {n: np.zeros((flights, replicas), dtype=bool) for n in names}
    phase_sums = {n: np.zeros((flights, num_segments, replicas)) for n in names}
    logs: dict[str, list[tuple[int, np.ndarray, np.ndarray, np.ndarray]]] = {n: [] for n in names}
    metas = {n: p for n, p in policies.items() if isinstance(p, MetaPolicy)}
    for meta in metas.values():  # a new mission: fresh samplers, then carried over
        meta.carry_over = False
        meta.reset(replicas)
        meta.carry_over = True
    bar = _bar(flights, progress)
    for f in range(flights):
        segments = (
            [campaign.segments[int(segment_of_flight[f])]]
            if segment_of_flight is not None
            else list(campaign.segments)
        )
        # Every method flies the flight side by side (one batched attack), unless a GNSS
        # segment is in it: each method then flies alone, so that every method meets the
        # same spoofing draws (the sensor's stream is per row of its batch).
        if any(seg.channel == "position" for seg in segments):
            groups = [[n] for n in names]
        else:
            groups = [names]
        for group in groups:
            before = {
                n: (len(metas[n].decisions), len(metas[n].detected)) for n in group if n in metas
            }
            flown = _fly_flight(
                campaign, [policies[n] for n in group], f, reference, scenario, starts
            )
            for n, (episodes, sums) in zip(group, flown, strict=True):
                rewards[n][f] = [e.total_reward for e in episodes]
                safe[n][f] = [e.conflict_free for e in episodes]
                if sums is not None:
                    phase_sums[n][f] = sums
                if n in metas:
                    decided, seen = before[n]
                    logs[n] += [(f, *d) for d in metas[n].decisions[decided:]]
                    if metas[n].detected[seen:]:
                        run.detected.setdefault(n, []).extend(
                            (f, *d) for d in metas[n].detected[seen:]
                        )
        if bar is not None:
            bar.update(1)  # every method has flown flight f
    for n in names:
        run.flight_rewards[n] = rewards[n]
        run.conflict_free[n] = safe[n]
        if segment_of_flight is not None:
            run.segment_rewards[n] = np.stack(
                [rewards[n][segment_of_flight == k].mean(axis=0) for k in range(num_segments)]
            )
        else:
            run.segment_rewards[n] = phase_sums[n].mean(axis=0)
        if logs[n]:
            run.decisions[n] = logs[n]
    if bar is not None:
        bar.close()
    return run


def _fly_flight(campaign: Campaign, policies: Sequence, f: int, reference, scenario, starts):
    """Flight ``f`` of ``campaign`` for each of ``policies`` (side by side in one batch when
    there are several): per policy, its episodes and, for a flight campaign, the reward
    summed over each phase ``(S, R)`` (None for a mission)."""

    replicas = campaign.replicas
    policy = policies[0] if len(policies) == 1 else PolicyBlocks(list(policies), replicas)
    seeds = [campaign.seed + f * replicas + r for r in range(replicas)] * len(policies)
    attack_seed = campaign.seed + f
    sensor = None
    on_step = None
    sums = None
    if campaign.kind == "mission":
        seg = campaign.segments[int(campaign.flight_segment()[f])]
        flown = _attacked(policy, seg, attack_seed, reference)
        if seg.channel == "position":
            sensor = make_sensor(seg.attack, attack_seed)
    else:
        phases = [
            _attacked(policy, s, attack_seed + 7919 * i, reference)
            for i, s in enumerate(campaign.segments)
        ]
        flown = phased = PhasedPolicy(policy, phases, starts)
        sums = np.zeros((len(campaign.segments), len(seeds)))

        def on_step(step_rewards, live):
            # predict() has advanced the step: the step just flown is step - 1.
            sums[phased.phase_at(phased.step - 1)] += np.where(live, step_rewards, 0.0)

    episodes, _ = rollout(flown, scenario, seeds, sensor=sensor, on_step=on_step)
    cut = [slice(i * replicas, (i + 1) * replicas) for i in range(len(policies))]
    return [(episodes[c], None if sums is None else sums[:, c]) for c in cut]


def _bar(total: int, enabled: bool):
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, unit="flight", desc="campaign", leave=False)


# ------------------------------------------------------------------ figures
def segment_best(run: CampaignRun) -> np.ndarray:
    """The arm index best in hindsight on each segment (mean over replicas)."""
    table = np.stack([run.segment_rewards[a].mean(axis=1) for a in run.arm_names])  # (K, S)
    return table.argmax(axis=0)


def segment_best_fraction(run: CampaignRun, method: str = "adaptive") -> float:
    """Share of ``method``'s decisions on the segment's best arm, leaving out each UAV's
    first decision after every change (mean over segments)."""
    best = segment_best(run)
    campaign = run.campaign
    hits: dict[int, list[bool]] = {k: [] for k in range(len(campaign.segments))}
    seen: set[tuple[Any, int]] = set()  # (segment instance, env) already decided once
    for flight, envs, clocks, arms in run.decisions.get(method, []):
        for e, clock, arm in zip(envs.tolist(), clocks.tolist(), arms.tolist(), strict=True):
            k = campaign.segment_at(flight, clock)
            # A mission changes once per segment (at its first flight); a flight campaign
            # changes at every phase of every flight.
            instance = k if campaign.kind == "mission" else (flight, k)
            if (instance, e) not in seen:
                seen.add((instance, e))
                continue
            hits[k].append(arm == int(best[k]))
    fractions = [float(np.mean(h)) for h in hits.values() if h]
    return float(np.mean(fractions)) if fractions else float("nan")


def detection_rates(run: CampaignRun, method: str = "adaptive") -> list[float | None]:
    """Per segment: the share of ``method``'s decisions at which its detector read an
    attack (None without a condition table)."""
    campaign = run.campaign
    log = run.detected.get(method)
    if not log:
        return [None] * len(campaign.segments)
    flagged: dict[int, list[bool]] = {k: [] for k in range(len(campaign.segments))}
    for flight, _, clocks, conditions in log:
        for clock, condition in zip(clocks.tolist(), np.asarray(conditions).tolist(), strict=True):
            flagged[campaign.segment_at(flight, clock)].append(condition > 0)
    return [float(np.mean(v)) if v else None for _, v in sorted(flagged.items())]


def segment_best_flight_rewards(run: CampaignRun) -> np.ndarray:
    """``(F, R)`` rewards of the per-segment best arm (the dynamic oracle's flights)."""
    best = segment_best(run)
    campaign = run.campaign
    if campaign.kind == "mission":
        names = [run.arm_names[int(best[k])] for k in campaign.flight_segment()]
        return np.stack([run.flight_rewards[n][f] for f, n in enumerate(names)])
    # Flight kind: the best arm per phase, phases' sums added up (an oracle that switches
    # at each change); per flight the same pattern, so the mean over flights per phase.
    per_phase = np.stack(
        [run.segment_rewards[run.arm_names[int(b)]][k] for k, b in enumerate(best)]
    )  # (S, R)
    return np.tile(per_phase.sum(axis=0), (campaign.total_flights, 1))


def dynamic_regret(run: CampaignRun, method: str) -> np.ndarray:
    """Cumulative regret per flight (mean over replicas) against the per-segment best arm."""
    gap = segment_best_flight_rewards(run) - run.flight_rewards[method]
    return np.cumsum(gap.mean(axis=1))


def regret_bound_shape(run: CampaignRun, switch_every: int = 10) -> np.ndarray:
    """``√(K M T ln T)`` of Theorems 1–2 at the end of each flight (T: decisions per UAV,
    M: segments, K: arms), for comparing growth rates only (its constant is unknown)."""
    from skyshield.envs.scenarios import get_scenario

    per_flight = math.ceil(get_scenario(run.campaign.scenario).max_steps / switch_every)
    t = per_flight * np.arange(1, run.campaign.total_flights + 1)
    k, m = len(run.arm_names), len(run.campaign.segments)
    return np.sqrt(k * m * t * np.log(t))


def recovery_curves(run: CampaignRun, method: str) -> np.ndarray:
    """Mission kind: ``method``'s reward minus the segment's best arm's, for the flights
    since each change (rows: changes, columns: flights since the change; NaN-padded)."""
    campaign = run.campaign
    if campaign.kind != "mission":
        return np.zeros((0, 0))
    gap = (run.flight_rewards[method] - segment_best_flight_rewards(run)).mean(axis=1)
    lengths = [int(s.flights or 0) for s in campaign.segments]
    out = np.full((len(lengths) - 1, max(lengths)), np.nan)
    start = lengths[0]
    for i, n in enumerate(lengths[1:]):
        out[i, :n] = gap[start : start + n]
        start += n
    return out


# ------------------------------------------------------------------ summary
def run_summary(run: CampaignRun) -> dict[str, Any]:
    """The figures of one training seed's campaign."""
    means = {m: float(run.flight_rewards[m].mean()) for m in run.methods}
    fixed = {a: means[a] for a in run.arm_names}
    best_fixed = max(fixed, key=lambda a: fixed[a])
    best = segment_best(run)
    detected = detection_rates(run)
    out: dict[str, Any] = {
        "adaptive_reward": means["adaptive"],
        "calibrated_reward": means.get("calibrated", float("nan")),
        "best_fixed_reward": fixed[best_fixed],
        "best_fixed_member": best_fixed,
        "segment_best_reward": float(segment_best_flight_rewards(run).mean()),
        "segment_best_fraction": segment_best_fraction(run, "adaptive"),
        "calibrated_segment_best_fraction": segment_best_fraction(run, "calibrated"),
        "conflict_free": {m: float(run.conflict_free[m].mean()) for m in run.methods},
        "member_rewards": fixed,
        "per_segment": [
            {
                "segment": seg.label,
                "best_member": run.arm_names[int(best[k])],
                "attack_detected": detected[k],
                **{m: float(run.segment_rewards[m][k].mean()) for m in run.methods},
            }
            for k, seg in enumerate(run.campaign.segments)
        ],
        "regret": {
            m: dynamic_regret(run, m).tolist()
            for m in ("adaptive", "calibrated")
            if m in run.methods
        },
        "regret_bound_shape": regret_bound_shape(run).tolist(),
    }
    if run.campaign.kind == "mission":
        out["recovery"] = {
            m: _column_means(recovery_curves(run, m)).tolist()
            for m in ("adaptive", "calibrated")
            if m in run.methods
        }
    return out


def _column_means(table: np.ndarray) -> np.ndarray:
    """Column means over the finite entries (NaN where a column has none)."""
    finite = np.isfinite(table)
    counts = finite.sum(axis=0)
    sums = np.where(finite, table, 0.0).sum(axis=0)
    return np.divide(sums, counts, out=np.full(table.shape[1], np.nan), where=counts > 0)


#: The figures of ``campaign.json`` that are means over training seeds.
SEED_MEANS = (
    "adaptive_reward",
    "calibrated_reward",
    "best_fixed_reward",
    "segment_best_reward",
    "segment_best_fraction",
    "calibrated_segment_best_fraction",
)


def campaign_summary(runs: Sequence[CampaignRun], seeds: Sequence[int]) -> dict[str, Any]:
    """``campaign.json``: the means over training seeds, each seed's figures, and the 95%
    t-interval over seeds of adaptive − calibrated and adaptive − best fixed."""
    header = {
        "campaign": runs[0].campaign.name,
        "kind": runs[0].campaign.kind,
        "segments": [s.label for s in runs[0].campaign.segments],
        "adaptive_signal": runs[0].adaptive_signal,
        "flights": runs[0].campaign.total_flights,
        "replicas": runs[0].campaign.replicas,
    }
    return seed_summary(header, [run_summary(r) for r in runs], seeds)


def seed_summary(
    header: Mapping[str, Any], per_seed: Sequence[Mapping[str, Any]], seeds: Sequence[int]
) -> dict[str, Any]:
    """``campaign.json`` from its ``header`` and each training seed's :func:`run_summary`
    (also how runs over other seeds are pooled)."""
    out: dict[str, Any] = {
        **header,
        "training_seeds": list(seeds),
        **{k: float(np.mean([s[k] for s in per_seed])) for k in SEED_MEANS},
    }
    for other in ("calibrated", "best_fixed"):
        diffs = np.array([s["adaptive_reward"] - s[f"{other}_reward"] for s in per_seed])
        out[f"adaptive_minus_{other}"] = _t_interval(diffs)
    out["per_seed"] = list(per_seed)
    return out


def _t_interval(values: np.ndarray) -> dict[str, float]:
    """Mean and 95% Student-t interval over training seeds (NaN bounds for one seed): the
    interval the report's claim C7 gives the same quantity."""
    from skyshield.evaluation.stats import values_interval

    mean, low, high = values_interval(values)
    return {"mean": mean, "low": low, "high": high}


# ------------------------------------------------------------------- output
FLIGHT_FIELDS = (
    "training_seed",
    "method",
    "flight",
    "segment",
    "replica",
    "total_reward",
    "conflict_free",
)


def write_campaign(
    out: str | Path, runs: Sequence[CampaignRun], seeds: Sequence[int]
) -> list[Path]:
    """``campaign.json``, ``flights.csv`` (one row per method × flight × replica × seed) and
    the figures ``regret.png`` and, for a mission, ``recovery.png`` under ``out``; returns the
    paths."""
    import json

    from skyshield.io import atomic_write_csv, atomic_write_text

    out = Path(out)
    summary = campaign_summary(runs, seeds)
    rows = []
    for seed, run in zip(seeds, runs, strict=True):
        campaign = run.campaign
        segments = (
            campaign.flight_segment()
            if campaign.kind == "mission"
            else np.full(campaign.total_flights, -1)
        )
        for method in run.methods:
            for (f, r), reward in np.ndenumerate(run.flight_rewards[method]):
                rows.append(
                    {
                        "training_seed": seed,
                        "method": method,
                        "flight": f,
                        "segment": int(segments[f]),
                        "replica": r,
                        "total_reward": float(reward),
                        "conflict_free": bool(run.conflict_free[method][f, r]),
                    }
                )
    paths = [
        atomic_write_text(
            out / "campaign.json", json.dumps(_finite(summary), indent=2, allow_nan=False) + "\n"
        ),
        atomic_write_csv(out / "flights.csv", rows, FLIGHT_FIELDS),
    ]
    from skyshield.evaluation.figures import campaign_figures

    return paths + campaign_figures(summary, out)


def _finite(value: Any) -> Any:
    """NaN → None, recursively (JSON has no NaN)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    return value
