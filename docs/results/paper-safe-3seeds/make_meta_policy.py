"""Write training seed 0's constrained meta-policy (calibrated DTS) as a policy directory.

    python docs/results/paper-safe-3seeds/make_meta_policy.py [OUT]

Reads ``models/paper-safe-3seeds/seed0`` (the kept members and the calibrated DTS posterior)
and saves the meta-policy that the paper protocol evaluates (``switch_every`` 10, seed 0) to
``OUT`` (default ``runs/paper-safe-meta-dts``), so that ``skyshield fly`` and ``skyshield
encounters`` can fly it as ``--policy OUT``.
"""

import json
import sys
from pathlib import Path

from skyshield.agents.ensemble import load_kept_members
from skyshield.meta import build_meta_policy

ROOT = Path("models/paper-safe-3seeds/seed0")


def main() -> None:
    out = Path(sys.argv[1] if len(sys.argv) > 1 else "runs/paper-safe-meta-dts")
    reference, members, _ = load_kept_members(ROOT / "ensemble")
    calibration = json.loads((ROOT / "calibration" / "calibration.json").read_text())
    meta = build_meta_policy(
        reference, members, posterior=calibration["posteriors"]["dts"], switch_every=10, seed=0
    )
    print(meta.save(out))


if __name__ == "__main__":
    main()
