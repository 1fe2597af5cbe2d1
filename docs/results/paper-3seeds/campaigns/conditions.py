"""Write each seed's condition table beside its calibration (the adaptive mode's detector
and per-condition arm ranking): 20 calibration flights per arm, clean and white-box PGD-50 at
ε 0.5 … 2.5, detector window 10.

    python docs/results/paper-3seeds/campaigns/conditions.py
"""

from skyshield.agents.ensemble import load_kept_members
from skyshield.meta.conditions import calibrate_conditions

for seed in range(3):
    root = f"models/paper-3seeds/seed{seed}"
    reference, members, _ = load_kept_members(f"{root}/ensemble")
    table = calibrate_conditions(
        reference, members, "test", (0.5, 1.0, 1.5, 2.0, 2.5), episodes=20, seed=seed
    )
    print(table.save(f"{root}/calibration"), table.to_dict()["best"])
