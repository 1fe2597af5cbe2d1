"""DDPG training throughput: ours vs Stable-Baselines3, and our update vs a plain-torch floor.

Same env (the training scenario, one env), same networks (3 × 128 actor and critic), batch
128, one gradient update per env step, both on one torch thread. Env-steps/s are measured over
the learning phase only (after the random-action warm-up). The update comparison times one
DDPG update of our population learner (``P = 1``) against a minimal hand-written plain-torch
DDPG update of the same nets and optimisers, on the same filled replay data.

Ours runs its compiled gradient steps (:mod:`skyshield.agents.update_kernels`), as every
float32 training on one thread does; the same training and update are also timed with its
torch passes (``mlp_kernels.disabled()``), in the same run.

Prints one JSON line: ours_steps_per_s, sb3_steps_per_s, ratio_vs_sb3 (target ≥ 2),
update_ms, floor_update_ms, ratio_vs_floor (target ≤ 1.3), ours_torch_steps_per_s,
update_torch_ms, and compiled_speedup (ours over ours with the torch passes, env-steps/s).

Needs ``pip install 'skyshield[bench]'`` (stable-baselines3); ``make bench`` installs it.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import time

import numpy as np
import torch
from torch import nn

from skyshield import mlp_kernels
from skyshield.agents.algorithms import make_spec
from skyshield.agents.population import Population
from skyshield.agents.trainer import Callback, train
from skyshield.config import PRESETS

CONFIG = PRESETS["paper"].replace(torch_threads=1, eval_episodes=0, checkpoint_every=0)


class _LearningClock(Callback):
    """Env steps and wall time at the end of each episode (from the trainer's rows)."""

    def __init__(self) -> None:
        self.rows: list[dict] = []

    def on_episode_end(self, member, row) -> None:
        self.rows.append(row)


def _torch_passes(torch_passes: bool):
    return mlp_kernels.disabled() if torch_passes else contextlib.nullcontext()


def ours_steps_per_s(learning_episodes: int, torch_passes: bool = False) -> float:
    config = CONFIG.replace(exploration_episodes=2, episodes=2 + learning_episodes)
    clock = _LearningClock()
    with _torch_passes(torch_passes):
        train([make_spec("ddpg", 0)], config, callbacks=[clock])
    first, last = clock.rows[1], clock.rows[-1]  # end of exploration → end of training
    return (last["env_steps"] - first["env_steps"]) / (last["wall_s"] - first["wall_s"])


def sb3_steps_per_s(learning_starts: int, learning_steps: int) -> float:
    import gymnasium as gym
    from stable_baselines3 import DDPG
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.noise import NormalActionNoise

    import skyshield  # noqa: F401  (registers the env)

    class Clock(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps == learning_starts:
                self.start = time.perf_counter()
            return True

    env = gym.make("skyshield/Deconfliction-v0", scenario="train")
    model = DDPG(
        "MlpPolicy",
        env,
        learning_rate=CONFIG.critic_lr,
        buffer_size=CONFIG.buffer_size,
        learning_starts=learning_starts,
        batch_size=CONFIG.batch_size,
        tau=CONFIG.tau,
        gamma=CONFIG.gamma,
        train_freq=1,
        gradient_steps=1,
        action_noise=NormalActionNoise(np.full(3, CONFIG.noise_mean), np.full(3, CONFIG.noise_std)),
        policy_kwargs={"net_arch": list(CONFIG.hidden)},
        seed=0,
        device="cpu",
        verbose=0,
    )
    clock = Clock()
    model.learn(total_timesteps=learning_starts + learning_steps, callback=clock)
    return learning_steps / (time.perf_counter() - clock.start)


def our_update_ms(repeats: int, torch_passes: bool = False) -> float:
    pop = Population([make_spec("ddpg", 0)], CONFIG)
    obs = np.random.default_rng(0).normal(size=(1, 5000, 9))
    actions = np.random.default_rng(1).uniform(-1, 1, size=(1, 5000, 3))
    pop.buffer.add(obs, actions, np.zeros((1, 5000)), obs, np.zeros((1, 5000)))
    pop.normalizer.update(obs)
    active = np.ones(1, dtype=bool)
    with _torch_passes(torch_passes):
        for _ in range(20):
            pop.update(active)
        start = time.perf_counter()
        for _ in range(repeats):
            pop.update(active)
        return (time.perf_counter() - start) / repeats * 1e3


def floor_update_ms(repeats: int) -> float:
    """A minimal DDPG update in plain torch: same nets, optimisers, batch, soft targets."""

    def mlp(i, o):
        layers, width = [], i
        for h in CONFIG.hidden:
            layers += [nn.Linear(width, h), nn.ReLU()]
            width = h
        return nn.Sequential(*layers, nn.Linear(width, o))

    actor, critic, actor_t, critic_t = mlp(9, 3), mlp(12, 1), mlp(9, 3), mlp(12, 1)
    actor_t.load_state_dict(actor.state_dict())
    critic_t.load_state_dict(critic.state_dict())
    opt_a = torch.optim.SGD(
        actor.parameters(),
        lr=CONFIG.player_lr,
        momentum=CONFIG.player_momentum,
        weight_decay=CONFIG.weight_decay,
    )
    opt_c = torch.optim.Adam(critic.parameters(), lr=CONFIG.critic_lr)
    rng = np.random.default_rng(0)
    data = {
        k: torch.from_numpy(rng.normal(size=(5000, d)).astype(np.float32))
        for k, d in (("s", 9), ("a", 3), ("s2", 9))
    }
    params = [*actor.parameters(), *critic.parameters()]
    targets = [*actor_t.parameters(), *critic_t.parameters()]

    def update():
        rows = torch.from_numpy(rng.integers(0, 5000, CONFIG.batch_size))
        s, a, s2 = data["s"][rows], data["a"][rows], data["s2"][rows]
        r, d = torch.zeros(CONFIG.batch_size), torch.zeros(CONFIG.batch_size)
        with torch.no_grad():
            q2 = critic_t(torch.cat([s2, torch.tanh(actor_t(s2))], -1)).squeeze(-1)
            y = r + CONFIG.gamma * (1 - d) * q2
        loss = ((critic(torch.cat([s, a], -1)).squeeze(-1) - y) ** 2).mean()
        opt_c.zero_grad()
        loss.backward()
        opt_c.step()
        actor_loss = -critic(torch.cat([s, torch.tanh(actor(s))], -1)).mean()
        opt_a.zero_grad()
        actor_loss.backward()
        opt_a.step()
        with torch.no_grad():
            torch._foreach_lerp_(targets, params, CONFIG.tau)

    for _ in range(20):
        update()
    start = time.perf_counter()
    for _ in range(repeats):
        update()
    return (time.perf_counter() - start) / repeats * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=6, help="learning episodes (ours)")
    parser.add_argument("--steps", type=int, default=1500, help="learning steps (SB3)")
    parser.add_argument("--repeats", type=int, default=300, help="updates timed")
    args = parser.parse_args()
    torch.set_num_threads(1)
    update_ms, floor_ms = our_update_ms(args.repeats), floor_update_ms(args.repeats)
    update_torch_ms = our_update_ms(args.repeats, torch_passes=True)
    ours = ours_steps_per_s(args.episodes)
    sb3 = sb3_steps_per_s(learning_starts=300, learning_steps=args.steps)
    ours_torch = ours_steps_per_s(args.episodes, torch_passes=True)
    print(
        json.dumps(
            {
                "ours_steps_per_s": round(ours, 1),
                "sb3_steps_per_s": round(sb3, 1),
                "ratio_vs_sb3": round(ours / sb3, 3),
                "update_ms": round(update_ms, 3),
                "floor_update_ms": round(floor_ms, 3),
                "ratio_vs_floor": round(update_ms / floor_ms, 3),
                "ours_torch_steps_per_s": round(ours_torch, 1),
                "update_torch_ms": round(update_torch_ms, 3),
                "compiled_speedup": round(ours / ours_torch, 3),
            }
        )
    )


if __name__ == "__main__":
    main()
