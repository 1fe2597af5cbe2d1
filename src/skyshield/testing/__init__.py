"""Helpers for tests and benchmarks, not used by the library itself.

* :class:`ReferenceDeconfliction` (:mod:`skyshield.testing.reference`): a plain one-UAV
  implementation of the environment's equations, the oracle of the batched kernel and the
  baseline of ``benchmarks/env_throughput.py``;
* :func:`agents_from_population`: every member of an untrained population as a policy;
* :func:`tensor_file`: the tensor file a checkpoint names (to corrupt it in tests);
* :func:`navigation_data`: navigation data of UAVs at the origin and given intruders (for
  the monitor's, the reachable sets' and the track model's tests).
"""

from __future__ import annotations

from pathlib import Path

from skyshield.agents.checkpoint import read_document
from skyshield.agents.policy import TrainedAgent, member_agent
from skyshield.agents.population import Population
from skyshield.testing.reference import ReferenceDeconfliction


def navigation_data(centres, velocities, protection_level=None):
    """:class:`~skyshield.envs.simulator.NavigationData` of ``B`` UAVs at the origin heading
    along +x toward a goal at (10, 10, 5.5), with ``(B, N, 3)`` intruders at ``centres``
    moving at ``velocities`` (unit sphere parameters, default flow constants)."""
    import numpy as np

    from skyshield.envs.ifds import IFDSConstants
    from skyshield.envs.simulator import NavigationData

    b, n = centres.shape[:2]
    return NavigationData(
        np.zeros((b, 3)),
        np.tile([1.0, 0.0, 0.0], (b, 1)),
        np.array([10.0, 10.0, 5.5]),
        centres,
        velocities,
        np.ones((3, n, 1)),
        np.ones((3, n, 1)),
        np.ones(n),
        IFDSConstants(),
        protection_level=protection_level,
    )


def agents_from_population(population: Population) -> list[TrainedAgent]:
    """Every member of a population as a :class:`~skyshield.agents.TrainedAgent`."""
    return [member_agent(population, m) for m in range(population.members)]


def tensor_file(path_stem: str | Path, kind: str) -> Path:
    """The tensor file that the checkpoint ``STEM.json`` names (it may be missing)."""
    stem = Path(path_stem)
    meta = read_document(stem.with_suffix(".json"), kind)
    return stem.parent / meta.get("tensors_file", f"{stem.name}.safetensors")


__all__ = ["ReferenceDeconfliction", "agents_from_population", "tensor_file"]
