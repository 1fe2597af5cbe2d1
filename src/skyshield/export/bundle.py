"""A meta-policy as an ONNX bundle: its members' actors and its switching state as JSON.

``export_bundle(meta, DIR)`` writes::

    DIR/members/<arm>.onnx     each arm's actor (skyshield.export.actor), in arm order
    DIR/bundle.json            written last (it commits the bundle): the arms with their
                               files and SHA-256, the sampler's state (its Beta posterior),
                               switch_every, the fallback action, the parameter bounds

The bundle flies the **calibrated** mode (the paper's deployment): every ``switch_every``
steps with a finite observation, each UAV draws ``θ_k ~ Beta(S_k + a0, F_k + b0)`` for every
arm k from the calibrated posterior, with its own generator
``numpy.random.default_rng([sampler seed, uav index])``, and flies ``argmax θ`` (ties broken
uniformly with the same generator) until the next decision; no reward reaches the sampler at
test time. A non-finite observation does not advance the clock and repeats the last action
(before any, the fixed planner's). This is exactly :class:`~skyshield.meta.MetaPolicy` in
calibrated mode with a DTS or TS sampler, UAV ``i`` of a batch being env ``i``;
``examples/fly_onnx_bundle.py`` is the reference loop that flies it on onnxruntime and NumPy
alone. The online and adaptive modes need the critics and the self-induced attack (or the
detector and the sampler's updates) and are not exported.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from skyshield.agents.checkpoint import document_header
from skyshield.envs.simulator import PARAM_HIGH, PARAM_LOW, action_to_params
from skyshield.errors import ConfigError
from skyshield.export.actor import (
    DEFAULT_OPSET,
    INPUT,
    OBSERVATION_LAYOUT,
    OUTPUTS,
    export_actor,
    sha256_file,
)
from skyshield.io import atomic_write_text
from skyshield.policies import FixedIFDSPlanner

BUNDLE_FILE = "bundle.json"
BUNDLE_FORMAT = "skyshield-onnx-bundle"
MEMBERS_DIR = "members"
#: Samplers whose calibrated decision the bundle carries (a Beta posterior per arm).
BUNDLE_SAMPLERS = ("dts", "ts")


def export_bundle(meta: Any, directory: str | Path, opset: int = DEFAULT_OPSET) -> Path:
    """Write ``meta``'s bundle into ``directory`` (see the module docstring); returns the
    path of ``bundle.json``.

    Raises:
        ConfigError: a sampler other than DTS or TS (the calibrated decision of the others
            is not carried), or onnx is missing.
    """
    sampler = meta.sampler
    if sampler.name not in BUNDLE_SAMPLERS:
        allowed = ", ".join(BUNDLE_SAMPLERS)
        raise ConfigError(
            f"a bundle flies the calibrated mode with a Beta posterior ({allowed}); this "
            f"meta-policy's sampler is {sampler.name!r}"
        )
    directory = Path(directory)
    arms = []
    for arm in meta.arms:
        path = export_actor(arm, directory / MEMBERS_DIR / f"{arm.name}.onnx", opset)
        arms.append(
            {
                "name": arm.name,
                "file": f"{MEMBERS_DIR}/{path.name}",
                "sha256": sha256_file(path),
                "algorithm": arm.spec.algorithm,
                "alpha": arm.alpha,
            }
        )
    fallback = FixedIFDSPlanner().action  # what MetaPolicy flies before any finite input
    doc = {
        **document_header(BUNDLE_FORMAT),
        "mode": "calibrated",
        "exported_from_mode": meta.mode,
        "switch_every": int(meta.switch_every),
        "arms": arms,
        "sampler": sampler.state(),
        "uav_generator": "numpy.random.default_rng([sampler.seed, uav])",
        "fallback_action": [float(x) for x in fallback],
        "fallback_params": [float(x) for x in action_to_params(fallback)],
        "param_low": PARAM_LOW,
        "param_high": PARAM_HIGH,
        "input": INPUT,
        "outputs": list(OUTPUTS),
        "observation": list(OBSERVATION_LAYOUT),
        "opset": int(opset),
    }
    return atomic_write_text(directory / BUNDLE_FILE, json.dumps(doc, indent=2) + "\n")


__all__ = ["BUNDLE_FILE", "BUNDLE_FORMAT", "BUNDLE_SAMPLERS", "export_bundle"]
