"""Evaluation: methods under attack on shared seeded episodes, bootstrap statistics, the
paper's claims, the report and the ``reproduce`` pipeline.

``rollout`` (batched episodes of any policy) lives in :mod:`skyshield.rollout`, below the
agents, and is re-exported here.
"""

from skyshield.rollout import EPISODE_FIELDS, EpisodeResult, rollout

__all__ = ["EPISODE_FIELDS", "EpisodeResult", "rollout"]
