"""Fly the fixed-parameter IFDS planner through the 4-obstacle test scenario.

python examples/fly_planner.py
"""

from pathlib import Path

import gymnasium as gym

import skyshield  # registers skyshield/Deconfliction-v0
from skyshield.envs import plot_trajectory, save_figure

env = gym.make("skyshield/Deconfliction-v0", scenario="test")
planner = skyshield.FixedIFDSPlanner(rho0=1.0, sigma0=1.5, theta=1.5)

obs, info = env.reset(seed=0)
done = False
while not done:
    obs, reward, terminated, truncated, info = env.step(planner.predict(obs))
    done = terminated or truncated
print({k: info[k] for k in ("conflicts", "min_separation", "reached_goal", "steps")})
out = Path("runs") / "planner_episode.png"  # runs/ is the project's ignored output folder
out.parent.mkdir(exist_ok=True)
save_figure(plot_trajectory(env.unwrapped.trajectory), out)
print(f"wrote {out}")
