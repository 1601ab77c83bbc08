"""Policies: the protocol, the VOTE torch model, remote clients (no simulator imports)."""

from vote_ctrl.policy.base import Observation, Policy

__all__ = ["Observation", "Policy"]
