"""Crash safety: training processes killed with SIGKILL, at random moments and inside saves.

A killed run resumes, loses at most one completed episode per member, and ends with the
weights of the uninterrupted run; a save interrupted at any point leaves a readable
checkpoint (the old one or the new one), never a partially written file.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from skyshield.agents.algorithms import make_spec
from skyshield.agents.checkpoint import read_checkpoint
from skyshield.agents.policy import AGENT_FORMAT, TrainedAgent
from skyshield.agents.trainer import STATE_FORMAT, train
from skyshield.config import PRESETS
from skyshield.errors import CheckpointError
from skyshield.testing import tensor_file

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="SIGKILL is POSIX")

DRIVER = Path(__file__).with_name("crash_driver.py")
CONFIG = PRESETS["smoke"].replace(
    num_envs=1, exploration_episodes=3, eval_episodes=1, torch_threads=1
)
POPULATION = [make_spec("ddpg", 3), make_spec("ar-ddpg", 3, 0.2)]
SINGLE = [make_spec("ddpg", 4)]


def _job(root: Path, specs, config) -> Path:
    dirs = [str(root / "run" / s.name) for s in specs]
    path = root / "job.json"
    path.write_text(
        json.dumps(
            {"config": config.to_dict(), "dirs": dirs, "specs": [s.to_dict() for s in specs]}
        )
    )
    return path


def _start(job: Path, log: Path, *, resume: bool, fault: str | None = None):
    argv = [sys.executable, str(DRIVER), str(job), str(log)]
    argv += ["--resume"] if resume else []
    argv += ["--fault", fault] if fault else []
    return subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def _dirs(job: Path) -> list[Path]:
    return [Path(d) for d in json.loads(job.read_text())["dirs"]]


def _checkpointed(job: Path) -> list[int]:
    """Completed episodes recorded in each member's checkpoint (0 without one)."""
    counts = []
    for d in _dirs(job):
        try:
            meta, _ = read_checkpoint(d / "checkpoint" / "state", STATE_FORMAT)
            counts.append(meta["counters"]["completed"])
        except CheckpointError as exc:
            assert "no checkpoint" in str(exc), exc  # nothing else is acceptable
            counts.append(0)
    return counts


def _logged(log: Path, members: int) -> list[int]:
    """Distinct episodes each member ever completed (re-flown ones counted once)."""
    lines = set(log.read_text().split("\n")) - {""} if log.exists() else set()
    per = Counter(int(line.split()[0]) for line in lines)
    return [per[m] for m in range(members)]


def _finish(job: Path, log: Path) -> None:
    done = _start(job, log, resume=any(_checkpointed(job)))
    _, err = done.communicate(timeout=600)
    assert done.returncode == 0, err


def _weights(directory: Path) -> dict[str, torch.Tensor]:
    return load_file(str(tensor_file(directory / "agent", AGENT_FORMAT)))


def _rows(directory: Path) -> list[dict]:
    meta, _ = read_checkpoint(directory / "checkpoint" / "state", STATE_FORMAT)
    return [{k: v for k, v in row.items() if k != "wall_s"} for row in meta["episodes"]]


def _assert_same_as(reference: Path, job: Path, specs, exact: bool) -> float:
    worst = 0.0
    for spec, d in zip(specs, _dirs(job), strict=True):
        ref, got = _weights(reference / spec.name), _weights(d)
        assert ref.keys() == got.keys()
        for key in ref:
            worst = max(worst, float((ref[key] - got[key]).abs().max()))
        if exact:
            assert _rows(d) == _rows(reference / spec.name)
        leftovers = [
            p.name
            for p in (d / "checkpoint").iterdir()
            if p.suffix == ".tmp" or p.name.startswith(".")
        ]
        assert not leftovers, leftovers
        assert len(list((d / "checkpoint").glob("state-*.safetensors"))) == 1
        TrainedAgent.load(d)
    if exact:
        assert worst == 0.0, worst
    return worst


REFERENCES = {
    "population": (POPULATION, 12),
    "single": (SINGLE, 6),
    "long population": (POPULATION, 40),
    "long single": (SINGLE, 40),
}


@pytest.fixture(scope="module")
def references(tmp_path_factory):
    """``references(name)``: directory and config of an uninterrupted run, trained once."""
    root, done = tmp_path_factory.mktemp("uninterrupted"), {}

    def get(name: str):
        if name not in done:
            specs, episodes = REFERENCES[name]
            config = CONFIG.replace(episodes=episodes)
            train(specs, config, [root / name / s.name for s in specs])
            done[name] = (root / name, config)
        return done[name]

    return get


@pytest.mark.parametrize(
    "kills, reference",
    [
        (3, "population"),
        pytest.param(25, "long population", marks=pytest.mark.slow),
        pytest.param(25, "long single", marks=pytest.mark.slow),
    ],
)
def test_sigkill_at_random_moments_resumes_losing_at_most_one_episode(
    tmp_path, references, kills, reference
):
    ref_dir, config = references(reference)
    specs = REFERENCES[reference][0]
    job, log = _job(tmp_path, specs, config), tmp_path / "episodes.log"
    rng = np.random.default_rng(kills)
    survived, lost = 0, []
    for _ in range(kills):
        seen = len(log.read_text().splitlines()) if log.exists() else 0
        proc = _start(job, log, resume=any(_checkpointed(job)))
        deadline = time.monotonic() + 300
        while (
            proc.poll() is None
            and time.monotonic() < deadline
            and (len(log.read_text().splitlines()) if log.exists() else 0) <= seen
        ):
            time.sleep(0.02)  # until this process has completed an episode of its own
        time.sleep(rng.uniform(0.0, 1.0))  # then a random moment
        proc.send_signal(signal.SIGKILL)
        _, err = proc.communicate(timeout=60)
        if proc.returncode == 0:
            break  # training finished before the kill landed
        assert proc.returncode == -signal.SIGKILL, err
        survived += 1
        done, saved = _logged(log, len(specs)), _checkpointed(job)
        lost += [d - s for d, s in zip(done, saved, strict=True)]
        assert all(0 <= d - s <= 1 for d, s in zip(done, saved, strict=True)), (done, saved)
    assert survived >= min(kills, 3)
    _finish(job, log)
    for d in _dirs(job):
        assert [row["episode"] for row in _rows(d)] == list(range(config.episodes))
    # One env per member: every checkpoint is at an episode boundary of its member, so the
    # resumed run is the uninterrupted one bit for bit, for populations too (members resumed
    # from different moments do not change each other's arithmetic).
    worst = _assert_same_as(ref_dir, job, specs, exact=True)
    print(
        f"kills survived: {survived}, episodes lost per kill and member: "
        f"{dict(Counter(lost))}, largest weight difference to the uninterrupted run "
        f"{worst:.2e}"
    )


@pytest.mark.parametrize(
    "fault, checkpoint_after",
    [
        ("state:tensor-partial:1", None),
        ("state:tensor-written:1", None),
        ("state:tensor-partial:3", 2),
        ("state:tensor-written:3", 2),
        ("state:json-partial:3", 2),
        ("state:json-written:3", 3),
        ("agent:tensor-written:1", 6),
        ("agent:json-partial:1", 6),
    ],
)
def test_a_kill_inside_a_save_leaves_the_old_or_the_new_checkpoint(
    tmp_path, references, fault, checkpoint_after
):
    ref_dir, config = references("single")
    job, log = _job(tmp_path, SINGLE, config), tmp_path / "episodes.log"
    proc = _start(job, log, resume=False, fault=fault)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == -signal.SIGKILL, err
    (run,) = _dirs(job)
    assert _checkpointed(job) == [checkpoint_after or 0]
    if fault.startswith("agent"):  # the run's agent is not there yet: a clear error
        with pytest.raises(CheckpointError, match="no checkpoint"):
            TrainedAgent.load(run)
    _finish(job, log)
    _assert_same_as(ref_dir, job, SINGLE, exact=True)  # one member, one env: bit for bit
