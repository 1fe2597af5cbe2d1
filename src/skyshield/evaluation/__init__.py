"""Rollouts and metrics over the batched environment."""

from skyshield.evaluation.rollout import EPISODE_FIELDS, EpisodeResult, rollout

__all__ = ["EPISODE_FIELDS", "EpisodeResult", "rollout"]
