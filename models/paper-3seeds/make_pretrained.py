"""Write the package's pretrained models (``src/skyshield/pretrained/``) from this run.

python models/paper-3seeds/make_pretrained.py

Copies training seed 0's agents (``agent.json`` and its tensor file, byte for byte: the
normal loader and its hash check read them; no replay buffer or optimiser state exists in
these checkpoints) and calibration, and writes one ``manifest.json`` per model: where it
came from, the commit, the package versions and training config, and its evaluation
figures read from ``docs/results/paper-3seeds`` (this seed's 100 episodes per cell, with
the interval of one seed's episodes — t for means, exact binomial for rates — and the three
seeds' summary row). Re-running it rewrites the same files.
"""

from __future__ import annotations

import csv
import gzip
import json
import shutil
from pathlib import Path
from typing import Any

from skyshield.evaluation.stats import summarize
from skyshield.io import atomic_write_text
from skyshield.pretrained import CALIBRATION_DIR, MANIFEST, manifest_header

REPO = Path(__file__).resolve().parents[2]
RUN = REPO / "models" / "paper-3seeds" / "seed0"
RESULTS = REPO / "docs" / "results" / "paper-3seeds"
OUT = REPO / "src" / "skyshield" / "pretrained"
SEED = 0

#: The run's own record (run.json) names no commit. The agents were committed in 994c502
#: ("The paper preset with three training seeds…"); the tree they were trained and
#: evaluated on is its parent, the last commit before the results were added.
TRAINED_AT = {
    "commit": "54d0e976d9ddfc3fa8349d40fd611ad7c968f82a",
    "committed_in": "994c502bcfb2b40aac6360b48c959338ca54bef8",
    "note": "inferred: the run's run.json names no commit; 'commit' is the parent of the "
    "commit that added the trained agents ('committed_in'), the tree the run finished on "
    "(its training was interrupted and resumed, docs/results/paper-3seeds/README.md)",
}

#: name → (run directory under seed0/, evaluation label, description)
AGENTS: dict[str, tuple[str, str, str]] = {
    "ddpg": ("ensemble/ddpg-seed0", "DDPG", "DDPG, the ensemble's reference (α = 0)"),
    **{
        f"ar-ddpg-alpha{a}": (
            f"ensemble/ar-ddpg-alpha{a}-seed0",
            f"AR-DDPG α={a}",
            f"action-robust DDPG (SGLD), α = {a}: an ensemble member",
        )
        for a in ("0.1", "0.2", "0.3", "0.4", "0.5")
    },
    "pr-mdp": ("baselines/pr-mdp", "PR-MDP", "PR-MDP baseline (Tessler et al. 2019), α = 0.1"),
    "nr-mdp": ("baselines/nr-mdp", "NR-MDP", "NR-MDP baseline (Tessler et al. 2019), α = 0.1"),
    "adv-ddpg": ("baselines/adv-ddpg", "AdvDDPG", "AdvDDPG baseline (Pattanaik et al. 2018)"),
}
ARMS = ["ddpg", *(f"ar-ddpg-alpha{a}" for a in ("0.1", "0.2", "0.3", "0.4", "0.5"))]
#: The evaluation's meta-policy settings (run.json's eval, seed = the training seed).
SETTINGS = {"switch_every": 10, "window": 32, "eps": 1.0, "fw_steps": 10, "seed": SEED}
METAS: dict[str, dict[str, Any]] = {
    "meta-dts": {
        "label": "meta DTS (calibrated)",
        "description": "the meta-policy, calibrated discounted Thompson sampling over DDPG "
        "and the five AR-DDPG members (the paper)",
        "mode": "calibrated",
        "sampler": "dts",
    },
    "meta-dts-online": {
        "label": "meta DTS (online)",
        "description": "the meta-policy in online mode: the calibrated DTS posterior, "
        "updated at test time from self-induced value shifts",
        "mode": "online",
        "sampler": "dts",
    },
    "meta-adaptive": {
        "label": "adaptive",
        "description": "the adaptive meta-policy: an input-consistency attack detector and "
        "the calibrated condition table pick the member",
        "mode": "adaptive",
        "sampler": "glr-klucb",
    },
}
CELLS_HEADLINE = (
    ("none", 0.0, "none", "clean"),
    ("pgd", 2.5, "white-box", "PGD 2.5 white-box"),
    ("gnss-zone", 0.0, "sensor", "gnss-zone"),
)
METRICS = ("total_reward", "conflict_free", "conflicts", "min_separation", "reached_goal")


def _run() -> dict[str, Any]:
    run = json.loads((RESULTS / "run.json").read_text())
    return {
        "command": "skyshield reproduce --preset paper --seeds 3 --out runs/paper-3seeds "
        "--workers 2 --eval-set \"modes=['calibrated']\"",
        "training_seed": SEED,
        "date": "2026-12-14",
        "trained_at": TRAINED_AT,
        "versions": {k: run[k] for k in ("skyshield", "python", "numpy", "torch")},
        "machine": run["machine"],
    }


def _episodes(path: Path) -> list[dict[str, Any]]:
    with gzip.open(path, "rt", newline="") as handle:
        rows = list(csv.DictReader(handle))
    for row in rows:
        row["eps"] = float(row["eps"])
        row["training_seed"] = int(row["training_seed"])
        row["episode"] = int(row["episode"])
        for key in ("conflict_free", "reached_goal"):
            row[key] = row[key] == "True"
    return rows


def _cells(summary: list[dict[str, Any]]) -> list[dict[str, Any]]:
    out = []
    for row in sorted(summary, key=lambda r: (r["attack"], r["threat_model"], float(r["eps"]))):
        cell: dict[str, Any] = {
            "attack": row["attack"],
            "eps": float(row["eps"]),
            "threat_model": row["threat_model"],
            "episodes": int(row["n"]),
            "training_seeds": int(row["training_seeds"]),
        }
        for metric in METRICS:
            for part in ("mean", "low", "high"):
                cell[f"{metric}_{part}"] = round(float(row[f"{metric}_{part}"]), 6)
        out.append(cell)
    return out


def _evaluation(label: str, rows: list[dict[str, Any]], three: list[dict[str, Any]], source):
    mine = [r for r in rows if r["method"] == label and r["training_seed"] == SEED]
    if not mine:
        raise SystemExit(f"no evaluation rows for {label!r}")
    this_seed = _cells(summarize(mine, METRICS))
    headline = []
    for attack, eps, threat, text in CELLS_HEADLINE:
        (cell,) = [
            c
            for c in this_seed
            if (c["attack"], c["eps"], c["threat_model"]) == (attack, eps, threat)
        ]
        headline.append(
            {
                "cell": text,
                "total_reward": round(cell["total_reward_mean"], 2),
                "conflict_free": round(cell["conflict_free_mean"], 3),
            }
        )
    return {
        "label": label,
        "source": source,
        "protocol": "the 4-obstacle test scenario, 100 episodes per cell (seeds 1000000 to "
        "1000099), PGD-50; grey-box through the DDPG surrogate, white-box through the "
        "method's own networks; means with 95% intervals (one seed: t over its episodes, exact binomial for rates)",
        "headline": headline,
        "this_model": this_seed,
        "three_training_seeds": _cells(
            [{**r, "n": int(r["n"])} for r in three if r["method"] == label]
        ),
    }


def _write(name: str, manifest: dict[str, Any]) -> None:
    text = json.dumps({**manifest_header(), **manifest}, indent=2)
    atomic_write_text(OUT / name / MANIFEST, text + "\n")


def main() -> None:
    run = _run()
    rows = _episodes(RESULTS / "results" / "episodes.csv.gz")
    online = _episodes(RESULTS / "online" / "episodes.csv.gz")
    with (RESULTS / "results" / "summary.csv").open() as handle:
        three = list(csv.DictReader(handle))
    with (RESULTS / "online" / "summary.csv").open() as handle:
        three_online = list(csv.DictReader(handle))
    ensemble = json.loads((RUN / "ensemble" / "manifest.json").read_text())
    gaps = {m["name"]: (m["delta_h"], m["kept"]) for m in ensemble["members"]}
    for name, (source, label, description) in AGENTS.items():
        target = OUT / name
        if target.exists():
            shutil.rmtree(target)
        target.mkdir(parents=True)
        agent = json.loads((RUN / source / "agent.json").read_text())
        for file in ("agent.json", agent["tensors_file"]):
            shutil.copyfile(RUN / source / file, target / file)
        training = {
            **run,
            "source": f"models/paper-3seeds/seed{SEED}/{source}",
            "algorithm": agent["spec"]["algorithm"],
            "alpha": agent["spec"]["alpha"],
            "member": agent["spec"]["name"],
            "progress": agent["progress"],
            "config": agent["config"],
        }
        if agent["spec"]["name"] in gaps:
            delta_h, kept = gaps[agent["spec"]["name"]]
            training.update(delta_h=delta_h, kept=kept)
        _write(
            name,
            {
                "name": name,
                "kind": "agent",
                "description": description,
                "training": training,
                "evaluation": _evaluation(
                    label, rows, three, "docs/results/paper-3seeds/results/episodes.csv.gz"
                ),
            },
        )
    calibration = OUT / CALIBRATION_DIR
    calibration.mkdir(exist_ok=True)
    for file in ("calibration.json", "conditions.json"):
        shutil.copyfile(RUN / "calibration" / file, calibration / file)
    campaign = json.loads((RESULTS / "campaign.json").read_text())
    ev = json.loads((RESULTS / "run.json").read_text())["eval"]
    calibration_settings = {
        "states": ev["calibration_states"],
        "steps_per_segment": ev["steps_per_segment"],
        "discount": ev["discount"],
        "schedule": json.loads((calibration / "calibration.json").read_text())["schedule"],
        "conditions": "conditions.json: docs/results/paper-3seeds/campaigns/conditions.py",
    }
    for name, spec in METAS.items():
        manifest: dict[str, Any] = {
            "name": name,
            "kind": "meta-policy",
            "description": spec["description"],
            "arms": ARMS,
            "mode": spec["mode"],
            "sampler": spec["sampler"],
            "settings": SETTINGS,
            "calibration": f"{CALIBRATION_DIR}/calibration.json",
            "calibration_settings": calibration_settings,
            "training": {**run, "source": f"models/paper-3seeds/seed{SEED}/calibration"},
        }
        if spec["mode"] == "adaptive":
            manifest["conditions"] = f"{CALIBRATION_DIR}/conditions.json"
            manifest["evaluation"] = _campaign_figures(campaign)
        else:
            source_rows, summary, path = (
                (online, three_online, "docs/results/paper-3seeds/online/episodes.csv.gz")
                if spec["mode"] == "online"
                else (rows, three, "docs/results/paper-3seeds/results/episodes.csv.gz")
            )
            manifest["evaluation"] = _evaluation(spec["label"], source_rows, summary, path)
        _write(name, manifest)
    print(f"wrote {OUT}")


def _campaign_figures(campaign: dict[str, Any]) -> dict[str, Any]:
    """The adaptive mode's figures: the attack campaigns of training seed 0."""
    per_campaign = {}
    headline = []
    for name in ("threat-switch", "paper-grid", "clean-pgd-clean"):
        doc = json.loads((RESULTS / "campaigns" / name / "campaign.json").read_text())
        seed = doc["per_seed"][doc["training_seeds"].index(SEED)]
        per_campaign[name] = {
            k: seed[k]
            for k in (
                "adaptive_reward",
                "calibrated_reward",
                "best_fixed_reward",
                "best_fixed_member",
                "segment_best_fraction",
            )
        } | {"conflict_free": seed["conflict_free"]}
        headline.append(
            {
                "cell": f"{name} campaign",
                "total_reward": round(seed["adaptive_reward"], 2),
                "conflict_free": round(seed["conflict_free"]["adaptive"], 3),
            }
        )
    del campaign
    return {
        "label": "adaptive",
        "source": "docs/results/paper-3seeds/campaigns/<campaign>/campaign.json",
        "protocol": "the built-in attack campaigns (docs/meta-policy.md): mean reward per "
        "flight and conflict-free rate over the campaign, training seed 0",
        "headline": headline,
        "campaigns": per_campaign,
    }


if __name__ == "__main__":
    main()
