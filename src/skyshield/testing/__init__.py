"""Helpers for tests and benchmarks, not used by the library itself.

* :class:`ReferenceDeconfliction` (:mod:`skyshield.testing.reference`): a plain one-UAV
  implementation of the environment's equations, the oracle of the batched kernel and the
  baseline of ``benchmarks/env_throughput.py``;
* :func:`agents_from_population`: every member of an untrained population as a policy;
* :func:`tensor_file`: the tensor file a checkpoint names (to corrupt it in tests).
"""

from __future__ import annotations

from pathlib import Path

from skyshield.agents.checkpoint import read_document
from skyshield.agents.policy import TrainedAgent, member_agent
from skyshield.agents.population import Population
from skyshield.testing.reference import ReferenceDeconfliction


def agents_from_population(population: Population) -> list[TrainedAgent]:
    """Every member of a population as a :class:`~skyshield.agents.TrainedAgent`."""
    return [member_agent(population, m) for m in range(population.members)]


def tensor_file(path_stem: str | Path, kind: str) -> Path:
    """The tensor file that the checkpoint ``STEM.json`` names (it may be missing)."""
    stem = Path(path_stem)
    meta = read_document(stem.with_suffix(".json"), kind)
    return stem.parent / meta.get("tensors_file", f"{stem.name}.safetensors")


__all__ = ["ReferenceDeconfliction", "agents_from_population", "tensor_file"]
