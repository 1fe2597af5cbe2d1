"""The report's run-time assurance section, its goal check and the shield's trajectory figure."""

from types import SimpleNamespace

import numpy as np
import pytest

from skyshield.evaluation.claims import NO_EFFECT, SHIELD_CONFLICT_FREE, cell_status, shield_goal
from skyshield.evaluation.figures import (
    SHIELD_EPISODE_CHOICES,
    ShieldFlight,
    fly_shield_comparison,
    pick_shield_episode,
    shield_trajectory_figure,
)
from skyshield.evaluation.report import _markdown, shield_section
from skyshield.evaluation.stats import summarize
from skyshield.safety import ShieldConfig

EPISODES = 100
CELLS = (("none", 0.0, "none"), ("pgd", 2.0, "white-box"), ("gnss-drift", 0.0, "sensor"))


def _rows(
    shielded_reward=-65.0,
    conflicts=None,
    planner=True,
    gnss_conflicts=EPISODES,
):
    """Two training seeds × 100 episodes of the planner, DDPG and DDPG + shield in a clean,
    a PGD and a GNSS cell; ``conflicts`` maps (cell index, training seed) to the number of
    shielded episodes with a conflict (the GNSS cell: ``gnss_conflicts`` in each seed)."""
    conflicts = dict(conflicts or {})
    rows = []
    for c, (attack, eps, tm) in enumerate(CELLS):
        for seed in (0, 1):  # the same rewards in every cell: only the shielded rows move
            planner_rewards = -70.0 + np.random.default_rng(seed).normal(0.0, 1.0, EPISODES)
            for method, reward, bad, interventions in (
                ("IFDS planner", planner_rewards, 0, 0),
                ("DDPG", planner_rewards + 12.0, 40, 0),
                (
                    "DDPG + shield",
                    planner_rewards + (shielded_reward + 70.0),
                    gnss_conflicts if tm == "sensor" else conflicts.get((c, seed), 0),
                    7,
                ),
            ):
                if method == "IFDS planner" and not planner:
                    continue
                for k in range(EPISODES):
                    rows.append(
                        {
                            "method": method,
                            "attack": attack,
                            "eps": eps,
                            "threat_model": tm,
                            "training_seed": seed,
                            "episode": k,
                            "total_reward": float(reward[k]),
                            "conflicts": int(k < bad),
                            "conflict_free": float(k >= bad),
                            "steps_in_conflict": 0,
                            "min_separation": 0.5,
                            "reached_goal": 1.0,
                            "path_length": 20.0,
                            "steps": 150,
                            "interventions": interventions,
                        }
                    )
    return rows


def _section(rows):
    settings = {"horizon": 30, "candidates": [[1.0, 1.5, 1.5], [3.0, 3.0, 0.3]]}
    return _markdown(shield_section(rows, summarize(rows), 2, settings), None)


def test_the_shield_section_reports_the_goal_met_with_its_numbers():
    rows = _rows()
    goal = shield_goal(rows)
    # The GNSS cell is outside the goal; the shielded method is checked in clean and PGD.
    assert [(c.method, c.cell) for c in goal.checks] == [
        ("DDPG + shield", ("none", 0.0, "none")),
        ("DDPG + shield", ("pgd", 2.0, "white-box")),
    ]
    assert goal.met and goal.verdict == "met"
    check = goal.checks[0]
    # No conflict in 100 episodes: the exact bound, not [100%, 100%].
    assert check.conflict_free == pytest.approx((1.0, 0.025 ** (1 / 100), 1.0))
    assert check.interventions[0] == 7
    # Counted over distinct encounters, no conflict bounds the rate, never at 100%.
    free, distinct = check.encounters
    assert free == distinct and distinct >= 2
    low, high = check.encounter_interval
    assert high == 1.0 and low == pytest.approx(0.025 ** (1 / distinct))
    low, high = check.reward_vs_planner[1:]
    assert check.reward_vs_planner[0] == pytest.approx(5.0) and low <= 5.0 <= high
    text = _section(rows)
    assert "## Run-time assurance shield" in text
    assert (
        "**Goal met** (in the 2 clean and observation-attack cells flown" in text
        and "1 of 1 shielded methods" in text
    )
    assert "Clopper–Pearson 95% intervals, the lower end clears 99% in 0 of the 2" in text
    assert "horizon = 30" in text and "2 recovery candidates" in text
    for heading in (
        "### Shield: clean",
        "### Shield: PGD ε 2, white-box",
        "### Shield: gnss-drift",
    ):
        assert heading in text
    clean = text.split("### Shield: clean")[1].split("###")[0]
    lines = [line for line in clean.splitlines() if line.startswith("| ")][1:]
    # The planner first as the reference, each method beside its shielded self.
    assert lines[0].startswith("| IFDS planner | -") and lines[0].endswith("| reference |")
    assert lines[1].startswith("| DDPG | -")
    assert (
        "| 60.0% [" in lines[1]
        and "| 100.0% [96.4%, 100.0%] | 7.0 [7.0, 7.0] | met |" in (lines[1])
    )
    gnss = text.split("### Shield: gnss-drift")[1]
    assert "outside the goal" in gnss and "0.0% [0.0%, 3.6%]" in gnss


def test_the_goal_check_flips_when_the_numbers_do():
    # One conflict in 100 episodes in each seed is 99%: still met; two in one seed is not.
    assert shield_goal(_rows(conflicts={(1, 0): 1, (1, 1): 1})).met
    at_limit = shield_goal(_rows(conflicts={(1, 0): 2, (1, 1): 1}))
    assert not at_limit.met and at_limit.verdict == "not met"
    (failed,) = [c for c in at_limit.checks if not c.passes]
    assert failed.cell == ("pgd", 2.0, "white-box") and not failed.safe and failed.efficient
    assert failed.conflict_free[0] == pytest.approx(0.985) and 0.985 < SHIELD_CONFLICT_FREE
    text = _section(_rows(conflicts={(1, 0): 2, (1, 1): 1}))
    assert "**Goal not met**" in text and "0 of 1 shielded methods" in text
    assert "the lowest is DDPG + shield, 98.5% [" in text and "(PGD ε 2, white-box)" in text
    assert "not met: conflict-free" in text
    # Safe but below the planner's reward: not met on the reward.
    slow = shield_goal(_rows(shielded_reward=-70.5))
    assert not slow.met and all(c.safe and not c.efficient for c in slow.checks)
    assert "not met: reward" in _section(_rows(shielded_reward=-70.5))
    # Without the planner's rows the reward part cannot be judged.
    missing = shield_goal(_rows(planner=False))
    assert missing.verdict == "not measurable" and "no IFDS planner rows" in missing.missing[0]
    assert "**Goal not measurable**" in _section(_rows(planner=False))


def test_no_shield_section_without_shielded_rows():
    rows = [r for r in _rows() if not r["method"].endswith("+ shield")]
    assert shield_section(rows, summarize(rows), 2) == []


def test_shielded_rows_do_not_decide_which_cells_count_for_the_paper():
    # Only the shielded method moves in the GNSS cell (0% conflict-free against 100% clean):
    # the cell still has no measurable effect for the paper's methods.
    summary = summarize(_rows())
    status = cell_status(summary)
    assert status[("gnss-drift", 0.0, "sensor")][0] == NO_EFFECT
    assert status == cell_status([r for r in summary if not r["method"].endswith("+ shield")])


def _flight(label, conflicts, interventions):
    return ShieldFlight(
        label, SimpleNamespace(conflicts=conflicts), None, np.arange(interventions), interventions
    )


def test_the_drawn_episode_is_chosen_by_the_stated_rule():
    def episode(alone, shielded, interventions):
        return (_flight("p", 0, 0), _flight("a", alone, 0), _flight("s", shielded, interventions))

    episodes = [episode(0, 0, 0), episode(0, 0, 3), episode(2, 1, 4), episode(1, 0, 5)]
    assert pick_shield_episode(episodes) == (3, SHIELD_EPISODE_CHOICES[0])
    assert pick_shield_episode(episodes[:3]) == (2, SHIELD_EPISODE_CHOICES[1])
    assert pick_shield_episode(episodes[:2]) == (1, SHIELD_EPISODE_CHOICES[2])
    assert pick_shield_episode(episodes[:1]) == (0, SHIELD_EPISODE_CHOICES[3])


HEAD_ON = """
name = "head-on"
start = [0, 2, 5]
start_noise = 0.0
goal = [10, 10, 5.5]
max_steps = 400

[[obstacles]]
shape = "sphere"
radius = 1.0
path = { kind = "line", start = [10, 10, 5.5], velocity = [-0.62, -0.5, -0.03] }

[[obstacles]]
shape = "sphere"
radius = 0.8
path = { kind = "line", start = [2, 9, 5], velocity = [0.3, -0.45, 0.0] }
"""


class WeakRepulsion:
    """Always the weakest repulsion and tangential flow the action space allows."""

    def predict(self, obs, deterministic=True):
        return np.tile(np.array([-1.0, -1.0, 0.0]), (np.atleast_2d(obs).shape[0], 1))


def _colour(image, rgb) -> int:
    """Pixels of ``image`` (floats in [0, 1]) within a small distance of ``rgb``."""
    pixels = np.round(255 * image[..., :3]).astype(int)
    return int((np.abs(pixels - np.array(rgb)).sum(axis=2) < 40).sum())


def test_the_shield_trajectory_figure_marks_the_recovery(tmp_path):
    from matplotlib.image import imread

    scenario = tmp_path / "head-on.toml"
    scenario.write_text(HEAD_ON)
    config = ShieldConfig()  # the defaults: a shorter horizon no longer sees the encounter
    (episode,) = fly_shield_comparison(
        WeakRepulsion(), str(scenario), [0], label="weak", config=config
    )
    planner, alone, shielded = episode
    assert [f.label for f in episode] == ["IFDS planner", "weak", "weak + shield"]
    assert planner.recovery_steps.size == alone.recovery_steps.size == 0
    # Kept out of the conflict the policy alone flies into, by flying the recovery.
    assert alone.result.conflicts > 0 and shielded.result.conflicts == 0
    steps = shielded.recovery_steps
    assert 0 < shielded.interventions <= steps.size < shielded.result.steps
    assert steps.max() < shielded.trajectory.positions.shape[0] - 1  # a step flown
    assert pick_shield_episode([episode]) == (0, SHIELD_EPISODE_CHOICES[0])
    path = shield_trajectory_figure(episode, tmp_path / "figures" / "shield.png", "head-on")
    assert path.is_file() and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    orange = _colour(imread(path), (255, 140, 0))  # the recovery markers and spans
    assert orange > 100
    without = ShieldFlight("weak + shield", shielded.result, shielded.trajectory, steps[:0])
    path = shield_trajectory_figure((planner, alone, without), tmp_path / "plain.png")
    assert _colour(imread(path), (255, 140, 0)) == 0


def test_a_method_of_some_seeds_only_is_paired_with_the_planner_on_those_seeds():
    """A member the ΔH rule dropped in a seed flies in the others only: its reward margin
    over the planner pairs the seeds it flew in (it raised on the shapes before)."""
    rows = [r for r in _rows() if not (r["method"] == "DDPG + shield" and r["training_seed"] == 1)]
    goal = shield_goal(rows)
    clean = next(c for c in goal.checks if c.cell == CELLS[0])
    assert clean.reward_vs_planner[0] == pytest.approx(5.0)  # −65 against −70, seed 0 alone
    assert len(summarize(rows)) == 9  # and the summary has every method-cell
