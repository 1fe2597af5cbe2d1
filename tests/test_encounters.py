"""The encounter model, pluggable traffic and the safety-case runner."""

from __future__ import annotations

import gzip
import hashlib
import json
import math

import numpy as np
import pytest
from gymnasium.utils import seeding
from scipy import stats

from skyshield.cli import main
from skyshield.envs import DeconflictionEnv
from skyshield.envs.encounters import (
    GEOMETRY,
    INTRUDER_CLASSES,
    EncounterModel,
    EncounterTraffic,
    IntruderClass,
    encounter_model_from_dict,
    get_encounter_model,
    standard_model,
)
from skyshield.envs.intruders import Envelope, TabulatedTraffic, envelope_report
from skyshield.envs.scenarios import test_scenario as paper_test_scenario
from skyshield.errors import ConfigError
from skyshield.evaluation.encounters import (
    ENCOUNTER_FIELDS,
    STREAMS,
    encounter_seed,
    read_encounters,
    run_encounters,
)
from skyshield.evaluation.stats import clopper_pearson, paired_risk_ratio, tail_rate
from skyshield.policies import FixedIFDSPlanner
from skyshield.rollout import rollout


def _draws(model: EncounterModel, n: int, first: int = 0):
    return [model.sample(seeding.np_random(first + k)[0]) for k in range(n)]


# ------------------------------------------------------------------ the model
def test_sampled_geometry_matches_the_documented_distributions():
    model = standard_model()
    draws = _draws(model, 3000)
    geometry = np.concatenate([e.geometry for e in draws])  # every slot, every encounter
    for g, name in enumerate(GEOMETRY):
        low, high = getattr(model, name)
        result = stats.kstest(geometry[:, g], stats.uniform(low, high - low).cdf)
        assert result.pvalue > 1e-3, (name, result)
    manoeuvre_end = np.concatenate([e.manoeuvre_end for e in draws])
    low, high = model.manoeuvre_end
    assert stats.kstest(manoeuvre_end, stats.uniform(low, high - low).cdf).pvalue > 1e-3
    # The categorical draws: sensing, count, class, with the documented weights.
    for values, weights in (
        ([e.sensing for e in draws], model.sensing),
        ([e.count for e in draws], model.counts),
        ([e.intruder_class for e in draws], {k: c.weight for k, c in model.classes.items()}),
    ):
        keys = list(weights)
        observed = np.array([values.count(k) for k in keys])
        p = np.array([weights[k] for k in keys], dtype=float)
        expected = p / p.sum() * len(values)
        assert stats.chisquare(observed, expected).pvalue > 1e-3, (keys, observed)


def test_a_wrong_distribution_is_detected():
    """The KS check above can fail: a model drawn narrower than documented does."""
    narrow = EncounterModel(t_cpa=(9.0, 11.0))
    sample = np.concatenate([e.geometry[:, 0] for e in _draws(narrow, 500)])
    low, high = standard_model().t_cpa
    assert stats.kstest(sample, stats.uniform(low, high - low).cdf).pvalue < 1e-6


@pytest.mark.parametrize(
    "envelope",
    [Envelope(), Envelope(max_speed=3.6, max_acceleration=0.6, max_turn_rate=10.0)],
)
def test_every_class_stays_inside_its_envelope(envelope):
    model = EncounterModel(
        classes={name: IntruderClass(1.0, envelope) for name in INTRUDER_CLASSES},
        relative_speed=(0.5, 2.5),
    )
    traffic = EncounterTraffic(model)
    traffic.bind(400, 0.1)
    idx = np.arange(400)
    traffic.reset(idx, [seeding.np_random(int(s))[0] for s in idx])
    for c, _name in enumerate(INTRUDER_CLASSES):
        rows = traffic.draw == c
        assert rows.sum() > 50
        used = np.concatenate(
            [
                traffic.table_velocities[i, : traffic.encounters[i].count]
                for i in np.flatnonzero(rows)
            ]
        )
        envelope.check(used, 0.1)  # raises if the generator left the envelope
        # Positions are the velocities integrated (trapezoid): no jump the envelope hides.
        p = traffic.positions[rows][:, :1]
        v = traffic.table_velocities[rows][:, :1]
        np.testing.assert_allclose(np.diff(p, axis=2), 0.5 * (v[:, :, 1:] + v[:, :, :-1]) * 0.1)
    report = envelope_report(traffic.table_velocities, 0.1)
    assert report["acceleration"] > 0.5 * envelope.max_acceleration  # the checks have bite


def test_envelope_check_rejects_a_violation():
    v = np.zeros((1, 3, 3))
    v[0, 1] = [1.0, 0.0, 0.0]
    with pytest.raises(ValueError, match="acceleration"):
        Envelope(max_acceleration=5.0).check(v, 0.1)


def test_a_straight_crosser_meets_the_nominal_ownship_at_its_cpa():
    model = EncounterModel(classes={"straight": IntruderClass(1.0)}, counts={1: 1.0})
    traffic = model.traffic(slots=1)
    traffic.bind(50, 0.1)
    idx = np.arange(50)
    traffic.reset(idx, [seeding.np_random(int(s))[0] for s in idx])
    scenario = traffic.scenario
    start, goal = np.array(scenario.start), np.array(scenario.goal)
    heading = (goal - start) / np.linalg.norm(goal - start)
    t = np.arange(traffic.max_steps + 1) * 0.1
    own = start + t[:, None] * heading
    for i in idx:
        e = traffic.encounters[i].primary()
        gap = np.linalg.norm(traffic.positions[i, 0] - own, axis=1)
        k = int(np.argmin(gap))
        assert abs(t[k] - e["t_cpa"]) <= 0.1 + 1e-9
        # Between grid points a straight crosser moves on its line.
        at = traffic.positions[i, 0, k] + traffic.table_velocities[i, 0, k] * (e["t_cpa"] - t[k])
        exact = np.linalg.norm(at - (start + e["t_cpa"] * heading))
        assert exact == pytest.approx(e["d_cpa"], abs=1e-9)
        closing = np.linalg.norm(traffic.table_velocities[i, 0, 0] - heading)
        assert closing == pytest.approx(e["relative_speed"], rel=1e-9)


def test_the_sealed_stream_is_fixed():
    """The first sealed encounters, as committed: a change of the model or of its draws
    changes the sealed stream, which must never happen silently."""
    model = standard_model()
    digest = hashlib.sha256()
    for k in range(20):
        e = model.sample(seeding.np_random(encounter_seed("sealed", k))[0])
        digest.update(f"{e.sensing},{e.count},{e.intruder_class}".encode())
        digest.update(np.round(e.geometry, 9).tobytes())
        digest.update(np.round(e.change, 9).tobytes())
    assert digest.hexdigest()[:16] == SEALED_DIGEST
    assert STREAMS == {"tuning": 2_000_000_000, "sealed": 3_000_000_000}


SEALED_DIGEST = "23dec6455569ec16"


# ------------------------------------------------------------------ traffic
class _Circle(TabulatedTraffic):
    """A user's own traffic: one intruder circling the route's middle."""

    def fill(self, idx, rngs):
        t = np.arange(self.max_steps + 1) * self.dt
        phase = np.array([rngs[int(i)].uniform(0, 2 * np.pi) for i in idx])
        angle = 0.5 * t[None, :] + phase[:, None]
        pos = np.stack([5 + 2 * np.cos(angle), 6 + 2 * np.sin(angle), 5 + 0 * angle], -1)
        vel = np.stack([-np.sin(angle), np.cos(angle), 0 * angle], -1)
        return pos[:, None], vel[:, None], np.full(len(idx), 150)


def test_a_user_traffic_flies_in_rollout_and_in_the_env():
    scenario = paper_test_scenario()
    import dataclasses

    from skyshield.envs.scenarios import Obstacle

    one = dataclasses.replace(
        scenario, obstacles=(Obstacle.sphere(1.0),), path_sets=((scenario.path_sets[0][0],),)
    )
    results, _ = rollout(FixedIFDSPlanner(), one, [3, 4], traffic=_Circle(1, 200))
    assert all(r.steps <= 150 for r in results)
    env = DeconflictionEnv(one, traffic=_Circle(1, 200))
    env.reset(seed=3)
    done, info = False, {}
    while not done:
        _, _, term, trunc, info = env.step(FixedIFDSPlanner().predict(np.zeros(9)))
        done = term or trunc
    assert info["min_separation"] == pytest.approx(results[0].min_separation, abs=1e-9)
    with pytest.raises(ConfigError, match="obstacles"):
        rollout(FixedIFDSPlanner(), scenario, [0], traffic=_Circle(1, 200))


def test_a_single_env_flies_the_runners_encounter(tmp_path):
    model = standard_model()
    run_encounters(["planner"], out=tmp_path, encounters=6, shard_size=6, progress=False)
    rows = read_encounters(tmp_path / "encounters.csv.gz")
    for row in rows[:3]:
        env = DeconflictionEnv(
            model.scenario(row["sensing"], slots=row["intruders"]),
            traffic=model.traffic(slots=row["intruders"]),
        )
        env.reset(seed=row["seed"])
        done, info = False, {}
        while not done:
            _, _, term, trunc, info = env.step(FixedIFDSPlanner().predict(np.zeros(9)))
            done = term or trunc
        assert info["min_separation"] == pytest.approx(row["min_separation"], abs=1e-4)
        assert info["steps"] == row["steps"]


# ------------------------------------------------------------------ the runner
def _run(out, **kw):
    settings = {
        "out": out,
        "encounters": 8,
        "shard_size": 4,
        "progress": False,
        "attacks": ["none", "gnss-drift"],
    }
    settings.update(kw)
    return run_encounters(["pretrained:ddpg"], **settings)


def test_safety_json_has_every_row_and_honest_intervals(tmp_path):
    path = _run(tmp_path, shield=True)
    safety = json.loads(path.read_text())
    rows = safety["rows"]
    cells = {(r["method"], r["attack"]) for r in rows}
    assert cells == {
        (m, a) for m in ("DDPG", "DDPG + shield", "IFDS planner") for a in ("none", "gnss-drift")
    }
    for r in rows:
        lo, hi = r["conflict_rate_ci"]
        assert lo <= r["conflict_rate"] <= hi
        assert hi > 0  # zero events bound the rate, never [0, 0]
        assert r["set"] == "tuning" and r["intruder_class"] in ("all", *INTRUDER_CLASSES)
        if r["method"] == "DDPG + shield":
            assert 0 <= r["intervention_rate"] <= 1
        else:
            assert r["risk_ratio_vs_unshielded"] is None
    encounters = read_encounters(tmp_path / "encounters.csv.gz")
    assert len(encounters) == 6 * 8 and set(encounters[0]) == set(ENCOUNTER_FIELDS)
    assert (tmp_path / "safety.md").is_file() and (tmp_path / "miss_distance_tail.png").is_file()


def test_a_resumed_run_equals_an_uninterrupted_one(tmp_path):
    whole = tmp_path / "whole"
    _run(whole)
    part = tmp_path / "part"
    _run(part, encounters=4)  # stopped after the first shard …
    shards = sorted((part / "shards").rglob("*.csv.gz"))
    shards[0].unlink()  # … and one of its files lost in the kill
    _run(part)
    assert gzip.decompress((part / "encounters.csv.gz").read_bytes()) == gzip.decompress(
        (whole / "encounters.csv.gz").read_bytes()
    )


def test_a_run_directory_refuses_other_settings(tmp_path):
    _run(tmp_path)
    with pytest.raises(ConfigError, match="other settings"):
        _run(tmp_path, eps=1.0)
    # Shards flown by another shield are not resumed either: run.json records its settings.
    run = json.loads((tmp_path / "run.json").read_text())
    assert run["shield"] is None
    with pytest.raises(ConfigError, match=r"other settings \(shield\)"):
        _run(tmp_path, shield=True)


def test_the_pool_and_ray_give_the_same_encounters(tmp_path):
    pytest.importorskip("ray")
    _run(tmp_path / "pool", workers=2)
    _run(tmp_path / "ray", workers=2, executor="ray")
    assert gzip.decompress((tmp_path / "pool" / "encounters.csv.gz").read_bytes()) == (
        gzip.decompress((tmp_path / "ray" / "encounters.csv.gz").read_bytes())
    )


# ------------------------------------------------------------------ bad input
@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("t_cpa = [12, 8]\n", "t_cpa"),
        ("colour = 1\n", "colour: unknown key"),
        ("[classes.straight]\nweight = 1\nenvelope = { max_speed = -1 }\n", "max_speed"),
        ("[classes.straight]\nenvelope = { max_speed = 2 }\n", "below the fastest"),
        ("[classes.flying-saucer]\nweight = 1\n", "unknown class"),
        ("[counts]\n0 = 1\n", "counts"),
        ("t_cpa = [8, nan]\n", "t_cpa"),
    ],
)
def test_a_bad_model_file_gets_one_clear_error(tmp_path, capsys, text, message):
    path = tmp_path / "model.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message):
        get_encounter_model(path)
    code = main(["encounters", "--model", str(path), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err


def test_a_model_file_overrides_the_standard_model(tmp_path):
    path = tmp_path / "crossers.toml"
    path.write_text(
        'name = "crossers"\nd_cpa = [0, 1]\n[counts]\n2 = 1\n'
        "[classes.straight]\nweight = 1\n[classes.manoeuvre]\nweight = 0\n"
        "[classes.random-acceleration]\nweight = 0\n"
    )
    model = get_encounter_model(path)
    assert model.name == "crossers" and model.d_cpa == (0.0, 1.0)
    assert all(e.intruder_class == "straight" and e.count == 2 for e in _draws(model, 30))
    assert encounter_model_from_dict({}).t_cpa == standard_model().t_cpa


def test_the_cli_writes_the_safety_case(tmp_path, capsys):
    out = ["--out", str(tmp_path)]
    code = main(["encounters", "--encounters", "4", "--shard-size", "2", "--no-progress", *out])
    assert code == 0
    assert "IFDS planner" in capsys.readouterr().out
    assert main(["encounters", "--set", "holdout", "--out", str(tmp_path)]) == 2


# ------------------------------------------------------------------ statistics
def test_clopper_pearson_is_the_exact_interval():
    lo, hi = clopper_pearson(0, 1000)
    assert lo == 0.0 and hi == pytest.approx(1 - 0.025 ** (1 / 1000), rel=1e-9)
    lo, hi = clopper_pearson(7, 100)
    assert lo == pytest.approx(stats.beta.ppf(0.025, 7, 94), rel=1e-9)
    assert hi == pytest.approx(stats.beta.ppf(0.975, 8, 93), rel=1e-9)


def test_the_paired_risk_ratio_covers_the_truth():
    rng = np.random.default_rng(1)
    reference = rng.random(20000) < 0.2
    equipped = reference & (rng.random(20000) < 0.5)  # halves the risk, paired
    ratio, (lo, hi) = paired_risk_ratio(equipped, reference)
    assert lo < 0.5 < hi and ratio == pytest.approx(0.5, abs=0.03)
    ratio, (lo, hi) = paired_risk_ratio(np.zeros(100, bool), reference[:100])
    assert ratio == 0.0 and lo == 0.0 and 0 < hi < 1
    assert math.isnan(paired_risk_ratio(reference[:10], np.zeros(10, bool))[0])


def test_the_tail_estimate_recovers_a_known_rate():
    rng = np.random.default_rng(2)
    separation = rng.normal(2.0, 0.6, 20000)
    truth = stats.norm.cdf(-2.0 / 0.6)  # 4.3e-4: about 9 events in 20000
    tail = tail_rate(separation)
    assert tail is not None and tail["exceedances"] == 1000
    lo, hi = tail["ci"]
    assert lo < truth < hi and 0.25 * truth < tail["rate"] < 4 * truth
    assert tail_rate(rng.normal(0.0, 1.0, 5000)) is None  # half conflict: the count resolves it
    assert tail_rate(separation[:500]) is None  # too few encounters to fit


def test_a_scenario_file_names_the_classes_and_envelopes(tmp_path):
    from skyshield.envs.scenarios import get_scenario
    from skyshield.envs.simulator import DeconflictionSim

    path = tmp_path / "two.toml"
    path.write_text(
        'name = "two"\nsensors = true\n[encounters]\ncounts = { 2 = 1 }\n'
        "[encounters.classes.manoeuvre]\nweight = 1\n"
        "envelope = { max_speed = 4.5, max_turn_rate = 20 }\n"
        "[encounters.classes.straight]\nweight = 0\n"
        "[encounters.classes.random-acceleration]\nweight = 0\n"
    )
    scenario = get_scenario(path)
    assert scenario.num_obstacles == 2 and scenario.sensors is not None
    envelope = scenario.encounters.classes["manoeuvre"].envelope
    assert envelope == Envelope(max_speed=4.5, max_turn_rate=20.0)
    sim = DeconflictionSim(scenario, 20)
    sim.reset(np.ones(20, dtype=bool), [seeding.np_random(s)[0] for s in range(20)])
    assert isinstance(sim.traffic, EncounterTraffic)
    assert np.all(sim.path_set == INTRUDER_CLASSES.index("manoeuvre"))
    envelope.check(sim.traffic.table_velocities, 0.1)
    bad = tmp_path / "bad.toml"
    bad.write_text("[encounters]\nt_cpa = [1, 2, 3]\n[[obstacles]]\nradius = 1\npath = 1\n")
    with pytest.raises(ConfigError, match="obstacles: not allowed beside"):
        get_scenario(bad)
    bad.write_text("[encounters.classes.straight]\nenvelope = { max_acceleration = 0 }\n")
    with pytest.raises(ConfigError, match=r"encounters\.classes\.straight\.envelope"):
        get_scenario(bad)
