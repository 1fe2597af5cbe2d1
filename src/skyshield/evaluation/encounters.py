"""The safety case: policies flown through many encounters of an encounter model.

``run_encounters(policies, attacks=…, model=…, stream=…, encounters=N, out=DIR)`` flies every
policy (unshielded, behind the shield where ``shield``, and always the fixed planner: the
baseline) under every attack through encounters ``0 … N − 1`` of a stream, and writes

* ``DIR/shards/<cell>/<first>-<last>.csv.gz``: the encounters of one cell and shard, each
  written atomically as it finishes (a killed run resumes from them);
* ``DIR/encounters.csv.gz``: every cell's encounters, one row each (:data:`ENCOUNTER_FIELDS`);
* ``DIR/safety.json``: one row per method × attack × intruder class (docs/encounters.md has
  the schema), with Clopper–Pearson intervals, paired risk ratios against the same method
  unshielded and against the planner, and the tail estimate where the count cannot resolve
  the rate;
* ``DIR/safety.md`` and ``DIR/miss_distance_tail.png``: the page and its figure.

**Streams.** Encounter ``k`` of stream ``tuning`` is the encounter of seed
``2 000 000 000 + k``; of stream ``sealed``, seed ``3 000 000 000 + k`` — disjoint from each
other and from every other seed SkyShield uses. Use ``tuning`` freely; no setting of any
method or of the shield is chosen on ``sealed``.

**Determinism.** A shard's encounters are flown in batches grouped by sensing condition and
number of intruders (each encounter with exactly its intruders); an attack's random draws
are seeded by the shard and its batch, so the numbers depend only on the settings and the
shard size (recorded in ``DIR/run.json``), the same on the local pool and on Ray.

**Threat model.** Observation attacks are white-box (through each method's own networks, a
meta-policy's acting member), the attacker outside the shield (it perturbs the policy's
input only); sensor and surveillance attacks act on their channel for every method alike.
"""

from __future__ import annotations

import csv
import gzip
import io
import json
import math
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from skyshield.envs.encounters import (
    GEOMETRY,
    INTRUDER_CLASSES,
    EncounterModel,
    get_encounter_model,
)
from skyshield.errors import ConfigError
from skyshield.evaluation.methods import SHIELD_SUFFIX, method_key
from skyshield.io import atomic_write_bytes, atomic_write_text

if TYPE_CHECKING:
    from skyshield.safety import ShieldConfig

#: The first seed of each encounter stream.
STREAMS = {"tuning": 2_000_000_000, "sealed": 3_000_000_000}
#: Encounters per stream at most (the streams must not overlap).
MAX_ENCOUNTERS = 1_000_000_000
PLANNER_SPEC = "planner"
RUN_FORMAT = "skyshield-encounters"
RUN_VERSION = 1

#: The columns of encounters.csv.gz.
ENCOUNTER_FIELDS = (
    "set",
    "encounter",
    "seed",
    "method",
    "attack",
    "shield",
    "intruder_class",
    "intruders",
    "sensing",
    *GEOMETRY,
    "min_separation",
    "conflict",
    "conflicts",
    "reached_goal",
    "progress",
    "total_reward",
    "steps",
    "interventions",
    "escapes",
    "unassured",
)
#: The columns of an encounters file written before the shield counted escapes and
#: unassured steps (read with both as 0).
_EARLIER_FIELDS = ENCOUNTER_FIELDS[:-2]


def encounter_seed(stream: str, k: int) -> int:
    """The seed of encounter ``k`` of ``stream``."""
    check_stream(stream)
    if not 0 <= k < MAX_ENCOUNTERS:
        raise ConfigError(f"encounter index must be in [0, {MAX_ENCOUNTERS}), got {k}")
    return STREAMS[stream] + int(k)


def check_stream(stream: str) -> None:
    if stream not in STREAMS:
        raise ConfigError(f"unknown encounter set {stream!r} (choose from {', '.join(STREAMS)})")


@dataclass(frozen=True)
class Cell:
    """One method (a ``--policy`` value), shielded or not, under one attack."""

    policy: str
    shield: bool
    attack: str

    @property
    def key(self) -> str:
        """A directory name for the cell's shards."""
        slug = re.sub(r"[^A-Za-z0-9._-]+", "-", self.policy).strip("-") or "policy"
        return f"{slug}{'+shield' if self.shield else ''}@{self.attack}"


def method_label(policy: str) -> str:
    """How tables name a ``--policy`` value: ``IFDS planner``, a shipped model's label
    (``DDPG``, ``meta DTS (calibrated)``), or a directory's name."""
    from skyshield.pretrained import PREFIX, info

    if policy == PLANNER_SPEC:
        from skyshield.evaluation.methods import PLANNER

        return PLANNER
    if policy.startswith(PREFIX):
        return info(policy.removeprefix(PREFIX)).label
    return Path(policy).name


def check_attack(name: str) -> str:
    """``none``, an observation, sensor or surveillance attack name (ConfigError else)."""
    from skyshield.attacks import OBSERVATION_ATTACKS, SENSOR_ATTACKS, SURVEILLANCE_ATTACKS

    known = ("none", *OBSERVATION_ATTACKS, *SENSOR_ATTACKS, *SURVEILLANCE_ATTACKS)
    if name not in known:
        raise ConfigError(f"unknown attack {name!r} (choose from {', '.join(known)})")
    return name


# ------------------------------------------------------------------ one shard
def fly_shard(
    cell: Cell,
    model: EncounterModel,
    stream: str,
    first: int,
    last: int,
    eps: float,
    pgd_steps: int,
    track_check: bool,
    shield_config: ShieldConfig | None = None,
) -> list[dict[str, Any]]:
    """Fly encounters ``first … last − 1`` of ``stream`` for one cell (behind
    ``shield_config``, default the shield's defaults, where the cell is shielded); one row
    each."""
    from gymnasium.utils import seeding

    from skyshield.rollout import rollout

    _one_thread()
    policy = _load(cell.policy)
    seeds = [encounter_seed(stream, k) for k in range(first, last)]
    draws = [model.sample(seeding.np_random(s)[0]) for s in seeds]
    groups: dict[tuple[str, int], list[int]] = {}
    for j, e in enumerate(draws):
        groups.setdefault((e.sensing, e.count), []).append(j)
    rows: list[dict[str, Any]] = [{} for _ in seeds]
    for batch, key in enumerate(sorted(groups)):
        sensing, count = key
        members = groups[key]
        attack_seed = first * 64 + batch
        flown, channels = _attacked(policy, cell, eps, pgd_steps, attack_seed)
        if cell.shield:
            from skyshield.safety import ShieldedPolicy

            flown = ShieldedPolicy(flown, shield_config)
        if track_check:
            from skyshield.safety.plausibility import TrackPlausibility

            channels["track_check"] = TrackPlausibility()
        traffic = model.traffic(slots=count)
        results, _ = rollout(
            flown,
            model.scenario(sensing, slots=count),
            [seeds[j] for j in members],
            traffic=traffic,
            **channels,
        )
        zero = np.zeros(len(members), dtype=np.int64)
        stats = flown.episode_stats() if cell.shield else {}
        counts = zip(
            stats.get("interventions", zero),
            stats.get("escapes", zero),
            stats.get("unassured", zero),
            strict=True,
        )
        route = float(np.linalg.norm(np.subtract(traffic.scenario.goal, traffic.scenario.start)))
        for j, result, (n, escapes, unassured) in zip(members, results, counts, strict=True):
            e = draws[j]
            rows[j] = {
                "set": stream,
                "encounter": first + j,
                "seed": seeds[j],
                "method": method_label(cell.policy) + (SHIELD_SUFFIX if cell.shield else ""),
                "attack": cell.attack,
                "shield": int(cell.shield),
                "intruder_class": e.intruder_class,
                "intruders": e.count,
                "sensing": e.sensing,
                **{k: round(v, 4) for k, v in e.primary().items()},
                "min_separation": round(result.min_separation, 5),
                "conflict": int(result.conflicts > 0),
                "conflicts": result.conflicts,
                "reached_goal": int(result.reached_goal),
                "progress": round(1.0 - result.goal_distance / route, 4),
                "total_reward": round(result.total_reward, 4),
                "steps": result.steps,
                "interventions": int(n),
                "escapes": int(escapes),
                "unassured": int(unassured),
            }
    return rows


def _one_thread() -> None:
    import torch

    torch.set_num_threads(1)


def _load(policy: str):
    if policy == PLANNER_SPEC:
        from skyshield.policies import FixedIFDSPlanner

        return FixedIFDSPlanner()
    from skyshield.pretrained import load_policy

    return load_policy(policy)


def _attacked(policy, cell: Cell, eps: float, pgd_steps: int, seed: int):
    """``policy`` under the cell's attack and the rollout keywords of its channel."""
    from skyshield.attacks import (
        OBSERVATION_ATTACKS,
        SENSOR_ATTACKS,
        AttackedPolicy,
        make_sensor,
        make_surveillance_attack,
    )

    name = cell.attack
    if name == "none":
        return policy, {}
    if name in SENSOR_ATTACKS:
        return policy, {"sensor": make_sensor(name, seed)}
    if name in OBSERVATION_ATTACKS:
        params = {"steps": pgd_steps} if name == "pgd" else {}
        attack = OBSERVATION_ATTACKS[name](eps, seed=seed, **params)
        return AttackedPolicy(policy, attack), {}
    return policy, {"surveillance_attack": make_surveillance_attack(name)}


# ------------------------------------------------------------------ the run
def run_encounters(
    policies: Sequence[str],
    *,
    out: str | Path,
    attacks: Sequence[str] = ("none",),
    shield: bool = False,
    model: str | Path | EncounterModel = "standard",
    stream: str = "tuning",
    encounters: int = 1000,
    shard_size: int = 1000,
    eps: float = 2.5,
    pgd_steps: int = 50,
    track_check: bool = False,
    executor: str = "local",
    workers: int = 1,
    progress: bool = True,
    shield_config: ShieldConfig | None = None,
) -> Path:
    """Fly the safety case (see the module docstring); returns the path of safety.json.

    Every policy is flown unshielded and, with ``shield``, behind the shield
    (``shield_config``, default its defaults; run.json records it); the planner
    (``planner``) is always flown unshielded as the baseline. A run directory remembers its
    settings: re-running it resumes (finished shards are kept), may add policies, attacks or
    encounters, and refuses other settings (ConfigError)."""
    from skyshield.parallel import Task, make_executor, run_tasks

    check_stream(stream)
    encounter_model = get_encounter_model(model)
    if not 1 <= encounters <= MAX_ENCOUNTERS:
        raise ConfigError(f"encounters must be in 1–{MAX_ENCOUNTERS}, got {encounters}")
    if shard_size < 1:
        raise ConfigError(f"shard size must be ≥ 1, got {shard_size}")
    if not (math.isfinite(eps) and eps >= 0):
        raise ConfigError(f"eps must be a finite number ≥ 0, got {eps}")
    attacks = [check_attack(a) for a in dict.fromkeys(attacks)]
    names = list(dict.fromkeys([*policies, PLANNER_SPEC]))
    for policy in names:
        method_label(policy)  # an unknown shipped model fails here, before any flight
        if policy != PLANNER_SPEC:
            from skyshield.pretrained import is_pretrained

            if not is_pretrained(policy) and not Path(policy).is_dir():
                raise ConfigError(f"--policy {policy!r}: not a directory or pretrained:NAME")
    cells = [Cell(p, False, a) for p in names for a in attacks]
    if shield:
        cells += [Cell(p, True, a) for p in names if p != PLANNER_SPEC for a in attacks]
    out = Path(out)
    settings = {
        "model": encounter_model.name,
        "distributions": encounter_model.distributions(),
        "set": stream,
        "shard_size": int(shard_size),
        "eps": float(eps),
        "pgd_steps": int(pgd_steps),
        "track_check": bool(track_check),
        "shield": _shield_settings(shield_config) if shield else None,
    }
    _check_run(out, settings)
    shards = [(f, min(f + shard_size, encounters)) for f in range(0, encounters, shard_size)]
    todo = [(c, s) for s in shards for c in cells if not _shard_path(out, c, s).is_file()]
    tasks = [
        Task(
            (c, s),
            fly_shard,
            (c, encounter_model, stream, s[0], s[1], eps, pgd_steps, track_check, shield_config),
            priority=s[0],
        )
        for c, s in todo
    ]
    bar = None
    if progress and tasks:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(tasks), unit="shard", desc="encounters")

    def done(key, rows) -> None:
        cell, shard = key
        _write_rows(_shard_path(out, cell, shard), rows)
        if bar is not None:
            bar.update(1)

    if tasks:
        pool = make_executor(executor, min(workers, len(tasks)))
        try:
            run_tasks(pool, tasks, on_done=done)
        finally:
            pool.close()
            if bar is not None:
                bar.close()
    rows = [r for c in cells for s in shards for r in _read_rows(_shard_path(out, c, s))]
    _write_rows(out / "encounters.csv.gz", rows)
    safety = summarize_encounters(rows, settings, shards[-1][1])
    path = atomic_write_text(out / "safety.json", json.dumps(safety, indent=1) + "\n")
    from skyshield.evaluation.safety_page import write_safety_page

    write_safety_page(safety, rows, out)
    return path


def _shield_settings(config: ShieldConfig | None) -> dict[str, Any]:
    """The settings the shielded cells fly, for run.json: a run whose shards were flown
    with another shield is not resumed."""
    import dataclasses

    from skyshield.safety import ShieldConfig

    return _jsonable(dataclasses.asdict(config or ShieldConfig()))


def _check_run(out: Path, settings: Mapping[str, Any]) -> None:
    path = out / "run.json"
    doc = {"format": RUN_FORMAT, "format_version": RUN_VERSION, **settings}
    if path.is_file():
        try:
            old = json.loads(path.read_text(encoding="utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError):
            raise ConfigError(f"'{path}' is not a SkyShield encounter run") from None
        if old != json.loads(json.dumps(doc)):
            changed = sorted(k for k in doc if old.get(k) != json.loads(json.dumps(doc[k])))
            raise ConfigError(
                f"'{out}' holds an encounter run with other settings ({', '.join(changed)}); "
                "use another --out"
            )
        return
    atomic_write_text(path, json.dumps(doc, indent=1) + "\n")


def _shard_path(out: Path, cell: Cell, shard: tuple[int, int]) -> Path:
    return out / "shards" / cell.key / f"{shard[0]:09d}-{shard[1]:09d}.csv.gz"


def _write_rows(path: Path, rows: Iterable[Mapping[str, Any]]) -> Path:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=list(ENCOUNTER_FIELDS), lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    data = gzip.compress(buffer.getvalue().encode("utf-8"), mtime=0)
    return atomic_write_bytes(path, data)


_INTEGER = {"encounter", "seed", "shield", "intruders", "conflict", "conflicts"}
_INTEGER |= {"reached_goal", "steps", "interventions", "escapes", "unassured"}
_TEXT = {"set", "method", "attack", "intruder_class", "sensing"}


def _read_rows(path: Path) -> list[dict[str, Any]]:
    """The rows of an encounters file, typed."""
    with gzip.open(path, "rt", encoding="utf-8", newline="") as handle:
        reader = csv.DictReader(handle)
        fields = tuple(reader.fieldnames or ())
        if fields not in (ENCOUNTER_FIELDS, _EARLIER_FIELDS):
            raise ConfigError(f"'{path}' is not an encounters file of this SkyShield version")
        return [
            {
                "escapes": 0,
                "unassured": 0,
                **{
                    k: (v if k in _TEXT else int(v) if k in _INTEGER else float(v))
                    for k, v in row.items()
                },
            }
            for row in reader
        ]


def read_encounters(path: str | Path) -> list[dict[str, Any]]:
    """The rows of an ``encounters.csv.gz``."""
    return _read_rows(Path(path))


# ------------------------------------------------------------------ summary
def summarize_encounters(
    rows: Sequence[Mapping[str, Any]], settings: Mapping[str, Any], encounters: int
) -> dict[str, Any]:
    """safety.json: the run's settings and one row per method × attack × intruder class."""
    from skyshield.evaluation.stats import (
        clopper_pearson,
        paired_risk_ratio,
        t_interval,
        tail_rate,
    )
    from skyshield.safety import ShieldConfig

    cells: dict[tuple[str, str], list[Mapping[str, Any]]] = {}
    for r in rows:
        cells.setdefault((r["method"], r["attack"]), []).append(r)
    planner = method_label(PLANNER_SPEC)

    def conflicts_by_encounter(method: str, attack: str, cls: str) -> dict[int, int]:
        return {
            r["encounter"]: r["conflict"]
            for r in cells.get((method, attack), [])
            if cls == "all" or r["intruder_class"] == cls
        }

    def ratio(mine: dict[int, int], reference: dict[int, int]) -> tuple[Any, Any]:
        common = sorted(set(mine) & set(reference))
        if not common:
            return None, None
        value, ci = paired_risk_ratio(
            np.array([mine[k] for k in common]), np.array([reference[k] for k in common])
        )
        if not math.isfinite(value):
            return None, None
        return value, list(ci)

    attacks = list(dict.fromkeys(r["attack"] for r in rows))  # in the run's order

    def order(cell: tuple[str, str]) -> tuple:
        method, attack = cell  # the planner first, then each method beside its shielded self
        bare = method.removesuffix(SHIELD_SUFFIX)
        return (attacks.index(attack), bare != planner, bare, method != bare)

    out_rows = []
    for (method, attack), mine in sorted(cells.items(), key=lambda kv: order(kv[0])):
        shielded = method_key(method).shielded
        for cls in ("all", *INTRUDER_CLASSES):
            part = [r for r in mine if cls == "all" or r["intruder_class"] == cls]
            if not part:
                continue
            n = len(part)
            hits = int(sum(r["conflict"] for r in part))
            reward = np.array([r["total_reward"] for r in part])
            steps = sum(r["steps"] for r in part)
            interventions = sum(r["interventions"] for r in part)
            escapes = sum(r["escapes"] for r in part)
            unassured = sum(r["unassured"] for r in part)
            own = conflicts_by_encounter(method, attack, cls)
            bare = method.removesuffix(SHIELD_SUFFIX)
            rr_bare = ratio(own, conflicts_by_encounter(bare, attack, cls)) if shielded else None
            rr_planner = (
                ratio(own, conflicts_by_encounter(planner, attack, cls))
                if method != planner
                else (None, None)
            )
            tail = tail_rate(np.array([r["min_separation"] for r in part]))
            out_rows.append(
                {
                    "method": method,
                    "attack": attack,
                    "shield": shielded,
                    "set": settings["set"],
                    "intruder_class": cls,
                    "encounters": n,
                    "conflicts": hits,
                    "conflict_rate": hits / n,
                    "conflict_rate_ci": list(clopper_pearson(hits, n)),
                    "risk_ratio_vs_unshielded": rr_bare[0] if rr_bare else None,
                    "risk_ratio_vs_unshielded_ci": rr_bare[1] if rr_bare else None,
                    "risk_ratio_vs_planner": rr_planner[0],
                    "risk_ratio_vs_planner_ci": rr_planner[1],
                    "intervention_rate": interventions / steps if shielded and steps else 0.0,
                    "escape_rate": escapes / steps if shielded and steps else 0.0,
                    "unassured_rate": unassured / steps if shielded and steps else 0.0,
                    "alert_rate": (
                        float(np.mean([r["interventions"] > 0 for r in part])) if shielded else 0.0
                    ),
                    "reward_mean": float(reward.mean()),
                    "reward_mean_ci": list(t_interval(reward)),
                    "progress_mean": float(np.mean([r["progress"] for r in part])),
                    "goal_rate": float(np.mean([r["reached_goal"] for r in part])),
                    "min_separation_mean": float(np.mean([r["min_separation"] for r in part])),
                    "tail_conflict_rate": tail["rate"] if tail else None,
                    "tail_conflict_rate_ci": tail["ci"] if tail else None,
                    "tail_threshold": tail["threshold"] if tail else None,
                    "tail_exceedances": tail["exceedances"] if tail else None,
                }
            )
    from skyshield._version import __version__

    return {
        "format": "skyshield-safety",
        "format_version": 1,
        "library_version": __version__,
        "set": settings["set"],
        "first_seed": STREAMS[settings["set"]],
        "encounters": int(encounters),
        "model": settings["model"],
        "distributions": settings["distributions"],
        "shard_size": settings["shard_size"],
        "eps": settings["eps"],
        "pgd_steps": settings["pgd_steps"],
        "threat_model": "white-box (observation attacks), the attacker outside the shield",
        "track_check": settings["track_check"],
        "shield_config": settings.get("shield") or _jsonable(asdict(ShieldConfig())),
        "rows": out_rows,
    }


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    return value
