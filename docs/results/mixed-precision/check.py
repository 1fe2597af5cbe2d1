"""Does a change of the learner's arithmetic learn like the reference arithmetic?

Trains the ensemble population of the paper protocol (DDPG and the five AR-DDPG members,
paper networks and hyperparameters) for ``--seeds`` training seeds, once per variant, one
population per job, one torch thread each, ``--workers`` jobs side by side. The variants
(``--variants``, two of them): ``float32`` (the default updates: float32, the compiled
gradient kernels), ``bfloat16`` (``update_dtype = "bfloat16"``) and ``float32-torch``
(float32 with the torch passes, ``mlp_kernels.disabled()``). Same seeds, same episodes: the
runs of a seed start from the same weights and meet the same envs, so they differ only by
the arithmetic. Writes ``curves.csv`` in ``--out`` (every training episode's reward and the
evaluation reward of every member, seed and variant; its column is still named ``dtype``) and
prints one JSON line per seed, then the summary: per variant, the mean over members and seeds
of the last ``--tail`` training episodes' reward and of the evaluation reward, with the
spread over seeds. ``--from-csv`` only re-reads ``curves.csv``: the summary again, and
``curves.png`` (each variant's training reward per episode, mean over members and seeds,
10-episode moving average, with the seeds' range).

    python docs/results/mixed-precision/check.py --episodes 100 --seeds 3 --workers 2
    python docs/results/mixed-precision/check.py --from-csv
    python docs/results/mixed-precision/check.py --variants float32-torch,float32 \
        --out docs/results/compiled-updates

(This directory's ``curves.csv`` is the first command at 2fbf484, whose float32 updates were
the torch passes: what ``float32-torch`` names today.)
"""

import argparse
import contextlib
import csv
import json
import time
from pathlib import Path

import numpy as np

from skyshield import mlp_kernels
from skyshield.agents.algorithms import make_spec
from skyshield.agents.trainer import train
from skyshield.config import PRESETS
from skyshield.envs.render import save_figure
from skyshield.io import atomic_write_text
from skyshield.parallel import make_executor

HERE = Path(__file__).resolve().parent
ALPHAS = PRESETS["paper"].alphas
#: Each variant's ``update_dtype`` and whether it keeps the torch passes.
VARIANTS = {"float32": ("float32", False), "bfloat16": ("bfloat16", False)}
VARIANTS["float32-torch"] = ("float32", True)
COLOURS = {"float32": "tab:blue", "bfloat16": "tab:orange", "float32-torch": "tab:green"}


def job(seed: int, dtype: str, episodes: int) -> dict:
    update_dtype, torch_passes = VARIANTS[dtype]
    config = PRESETS["paper"].replace(
        episodes=episodes, update_dtype=update_dtype, torch_threads=1, checkpoint_every=0
    )
    specs = [make_spec("ddpg", seed), *(make_spec("ar-ddpg", seed, a) for a in ALPHAS)]
    start = time.perf_counter()
    with mlp_kernels.disabled() if torch_passes else contextlib.nullcontext():
        results = train(specs, config)
    return {
        "seed": seed,
        "dtype": dtype,
        "wall_s": time.perf_counter() - start,
        "members": {
            r.spec.name: {"rewards": r.training_rewards.tolist(), "eval": r.eval_reward}
            for r in results
        },
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--tail", type=int, default=20)
    parser.add_argument(
        "--variants", default="float32,bfloat16", help="two of " + ", ".join(VARIANTS)
    )
    parser.add_argument("--out", type=Path, default=HERE, help="directory of curves.csv/png")
    parser.add_argument("--from-csv", action="store_true", help="summarise curves.csv only")
    args = parser.parse_args()
    variants = args.variants.split(",")
    if len(variants) != 2 or not set(variants) <= set(VARIANTS):
        parser.error(f"--variants: two of {', '.join(VARIANTS)}")
    if args.from_csv:
        summarise(args.out / "curves.csv", args.tail, variants)
        return
    args.out.mkdir(parents=True, exist_ok=True)
    executor = make_executor("local", args.workers)
    jobs = [(job, (seed, dtype, args.episodes)) for seed in range(args.seeds) for dtype in variants]
    try:
        runs = executor.map(jobs)
    finally:
        executor.close()
    rows = [["dtype", "seed", "member", "episode", "reward"]]
    summary: dict[str, dict[str, list[float]]] = {}
    for run in runs:
        tail, evals = [], []
        for name, member in run["members"].items():
            for i, reward in enumerate(member["rewards"]):
                rows.append([run["dtype"], run["seed"], name, i, f"{reward:.4f}"])
            rows.append([run["dtype"], run["seed"], name, "eval", f"{member['eval']:.4f}"])
            tail.append(float(np.mean(member["rewards"][-args.tail :])))
            evals.append(member["eval"])
        line = {
            "seed": run["seed"],
            "dtype": run["dtype"],
            "wall_s": round(run["wall_s"], 1),
            "tail_reward": round(float(np.mean(tail)), 3),
            "eval_reward": round(float(np.mean(evals)), 3),
        }
        print(json.dumps(line))
        per = summary.setdefault(run["dtype"], {"tail": [], "eval": []})
        per["tail"].append(line["tail_reward"])
        per["eval"].append(line["eval_reward"])
    for dtype, per in summary.items():
        print(
            json.dumps(
                {
                    "dtype": dtype,
                    **{f"{k}_mean": round(float(np.mean(v)), 3) for k, v in per.items()},
                    **{
                        f"{k}_seed_sd": round(float(np.std(v, ddof=1)), 3) if len(v) > 1 else None
                        for k, v in per.items()
                    },
                }
            )
        )
    text = "\n".join(",".join(map(str, r)) for r in rows) + "\n"
    atomic_write_text(args.out / "curves.csv", text)


def summarise(path: Path, tail: int, variants: list[str]) -> None:
    """The summary lines and ``curves.png`` from ``curves.csv``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with path.open() as f:
        rows = list(csv.DictReader(f))
    curves: dict[tuple[str, str], dict[str, list[float]]] = {}
    evals: dict[tuple[str, str], list[float]] = {}
    for r in rows:
        key = (r["dtype"], r["seed"])
        if r["episode"] == "eval":
            evals.setdefault(key, []).append(float(r["reward"]))
        else:
            curves.setdefault(key, {}).setdefault(r["member"], []).append(float(r["reward"]))
    fig, ax = plt.subplots(figsize=(7, 4))
    for dtype in variants:
        colour = COLOURS[dtype]
        seeds = sorted(s for d, s in curves if d == dtype)
        per_seed = np.array([np.mean(list(curves[(dtype, s)].values()), axis=0) for s in seeds])
        kernel = np.ones(10) / 10
        smooth = np.array([np.convolve(c, kernel, mode="valid") for c in per_seed])
        x = np.arange(smooth.shape[1]) + 10
        ax.plot(x, smooth.mean(axis=0), color=colour, label=f"{dtype} (mean of {len(seeds)} seeds)")
        ax.fill_between(x, smooth.min(axis=0), smooth.max(axis=0), color=colour, alpha=0.2)
        tails = [float(np.mean(per_seed[i][-tail:])) for i in range(len(seeds))]
        means = [float(np.mean(evals[(dtype, s)])) for s in seeds]
        print(
            json.dumps(
                {
                    "dtype": dtype,
                    "tail_reward_per_seed": [round(t, 3) for t in tails],
                    "eval_reward_per_seed": [round(m, 3) for m in means],
                    "tail_mean": round(float(np.mean(tails)), 3),
                    "eval_mean": round(float(np.mean(means)), 3),
                }
            )
        )
    ax.set_xlabel("training episode")
    ax.set_ylabel("episode reward (10-episode mean)")
    ax.set_title(f"Ensemble population (DDPG + 5 AR-DDPG): {' vs '.join(variants)} updates")
    ax.legend()
    fig.tight_layout()
    fig.set_dpi(110)
    save_figure(fig, path.parent / "curves.png")


if __name__ == "__main__":
    main()
