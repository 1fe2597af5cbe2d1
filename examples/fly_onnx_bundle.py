"""Fly an exported meta-policy bundle on onnxruntime and NumPy alone (torch is never imported).

    skyshield export --policy pretrained:meta-dts --out runs/bundle
    python examples/fly_onnx_bundle.py runs/bundle --episodes 5
    python examples/fly_onnx_bundle.py runs/bundle --episodes 5 --shield   # behind the shield

``Bundle`` and ``OnboardMetaPolicy`` are all a companion computer needs: ``bundle.json``, the
member ONNX files, NumPy and onnxruntime. They reproduce SkyShield's calibrated-mode
MetaPolicy decision for decision (the rule: ``skyshield.export.bundle``). ``fly`` runs them in
SkyShield's simulator (the Gymnasium env, NumPy only) to show it; onboard, the observation is
built from the navigation solution and the intruder reports, and ``params`` (ρ0, σ0, ϑ) go
to the IFDS flow field (docs/deployment.md). With ``--shield`` the UAVs fly behind SkyShield's
run-time assurance shield (NumPy too), which reads the navigation data the simulator gives it.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

import numpy as np
import onnxruntime as ort


class Bundle:
    """The member models and the calibrated posterior of a bundle directory."""

    def __init__(self, directory: str | Path) -> None:
        root = Path(directory)
        doc = json.loads((root / "bundle.json").read_text(encoding="utf-8"))
        if doc.get("format") != "skyshield-onnx-bundle" or doc.get("mode") != "calibrated":
            raise ValueError(f"{root} is not a calibrated SkyShield ONNX bundle")
        options = ort.SessionOptions()
        options.intra_op_num_threads = 1  # one observation at a time: no thread pool
        self.sessions = []
        for arm in doc["arms"]:
            blob = (root / arm["file"]).read_bytes()
            if hashlib.sha256(blob).hexdigest() != arm["sha256"]:
                raise ValueError(f"{arm['file']} does not match bundle.json")
            self.sessions.append(
                ort.InferenceSession(blob, options, providers=["CPUExecutionProvider"])
            )
        self.names = [arm["name"] for arm in doc["arms"]]
        sampler = doc["sampler"]
        # The Beta posterior of every arm: S + a0, F + b0 (never updated in flight).
        self.a = np.asarray(sampler["stats"]["successes"], dtype=np.float64)
        self.a += sampler["params"]["a0"]
        self.b = np.asarray(sampler["stats"]["failures"], dtype=np.float64)
        self.b += sampler["params"]["b0"]
        self.seed = int(sampler["seed"])
        self.switch_every = int(doc["switch_every"])
        self.input, self.outputs = doc["input"], doc["outputs"]  # "observation"; params, action
        self.fallback = (
            np.asarray(doc["fallback_params"], dtype=np.float64),
            np.asarray(doc["fallback_action"], dtype=np.float64),
        )


class OnboardMetaPolicy:
    """One UAV's switching state: its generator, clock and acting arm.

    ``uav`` numbers the UAVs of a fleet (each draws from ``default_rng([seed, uav])``);
    UAV ``i`` makes the decisions of env ``i`` of a SkyShield rollout.
    """

    def __init__(self, bundle: Bundle, uav: int = 0) -> None:
        self.bundle = bundle
        self.rng = np.random.default_rng([bundle.seed, int(uav)])
        self.clock = 0  # steps flown on finite observations
        self.arm = 0
        self.last = bundle.fallback
        self.arms_flown: list[int] = []

    def select(self) -> int:
        """Thompson draw from the calibrated posterior; ties broken uniformly."""
        draws = self.rng.beta(self.bundle.a, self.bundle.b)
        best = np.flatnonzero(draws == draws.max())
        return int(best[0] if best.size == 1 else self.rng.choice(best))

    def act(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(params, action)`` for one raw observation of 9 floats: the IFDS parameters
        and the same in the env's [−1, 1] action space."""
        obs = np.asarray(obs, dtype=np.float64)
        if not np.isfinite(obs).all():
            return self.last  # hold the last action; the clock does not advance
        if self.clock % self.bundle.switch_every == 0:
            self.arm = self.select()
        session = self.bundle.sessions[self.arm]
        params, action = session.run(
            self.bundle.outputs, {self.bundle.input: obs[None].astype(np.float32)}
        )
        self.clock += 1
        self.arms_flown.append(self.arm)
        self.last = (params[0].astype(np.float64), action[0].astype(np.float64))
        return self.last


def fly(bundle: Bundle, scenario: str = "test", seeds=range(5)) -> list[dict]:
    """One episode per seed in SkyShield's simulator; UAV ``k`` flies ``seeds[k]``."""
    import gymnasium as gym

    import skyshield  # noqa: F401  (registers the env; the simulator is NumPy only)

    episodes = []
    for uav, seed in enumerate(seeds):
        env = gym.make("skyshield/Deconfliction-v0", scenario=scenario)
        policy = OnboardMetaPolicy(bundle, uav)
        obs, info = env.reset(seed=int(seed))
        total, actions, done = 0.0, [], False
        while not done:
            _params, action = policy.act(obs)
            actions.append(action)
            obs, reward, terminated, truncated, info = env.step(action)
            total += float(reward)
            done = terminated or truncated
        episodes.append(
            {
                "seed": int(seed),
                "total_reward": total,
                "conflicts": int(info["conflicts"]),
                "reached_goal": bool(info["reached_goal"]),
                "steps": len(actions),
                "actions": np.array(actions),
                "arms": policy.arms_flown,
            }
        )
        env.close()
    return episodes


class Fleet:
    """``OnboardMetaPolicy`` for a batch of UAVs as a SkyShield policy (``predict`` on
    ``(B, 9)``), so that it can fly in a rollout and behind the shield."""

    def __init__(self, bundle: Bundle) -> None:
        self.bundle = bundle
        self.reset(1)

    def reset(self, num_uavs: int) -> None:
        self.uavs = [OnboardMetaPolicy(self.bundle, k) for k in range(num_uavs)]

    def predict(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        return np.stack([uav.act(row)[1] for uav, row in zip(self.uavs, obs, strict=True)])


def fly_shielded(bundle: Bundle, scenario: str = "test", seeds=range(5)) -> list[dict]:
    """The same UAVs behind the run-time assurance shield (docs/safety.md), in one batch."""
    from skyshield import rollout
    from skyshield.safety import ShieldedPolicy

    shielded = ShieldedPolicy(Fleet(bundle))
    results, _ = rollout(shielded, scenario, list(seeds))
    interventions = shielded.episode_stats()["interventions"]
    return [
        {**r.as_row(), "interventions": int(n)} for r, n in zip(results, interventions, strict=True)
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("bundle", help="a directory written by 'skyshield export'")
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--scenario", default="test")
    parser.add_argument("--shield", action="store_true", help="fly behind the shield")
    args = parser.parse_args()
    bundle = Bundle(args.bundle)
    seeds = range(args.seed, args.seed + args.episodes)
    if args.shield:
        print(f"{'seed':>6} {'reward':>9} {'conflicts':>9} {'goal':>5} {'steps':>5} {'shield':>6}")
        for ep in fly_shielded(bundle, args.scenario, seeds):
            print(
                f"{ep['seed']:>6} {ep['total_reward']:>9.2f} {ep['conflicts']:>9d} "
                f"{'yes' if ep['reached_goal'] else 'no':>5} {ep['steps']:>5} "
                f"{ep['interventions']:>6}"
            )
        print(f"torch imported: {'torch' in sys.modules}")
        return
    print(f"{'seed':>6} {'reward':>9} {'conflicts':>9} {'goal':>5} {'steps':>5}  arms flown")
    for ep in fly(bundle, args.scenario, seeds):
        used = sorted(set(ep["arms"]))
        print(
            f"{ep['seed']:>6} {ep['total_reward']:>9.2f} {ep['conflicts']:>9d} "
            f"{'yes' if ep['reached_goal'] else 'no':>5} {ep['steps']:>5}  "
            + ", ".join(bundle.names[k] for k in used)
        )
    print(f"torch imported: {'torch' in sys.modules}")


if __name__ == "__main__":
    main()
