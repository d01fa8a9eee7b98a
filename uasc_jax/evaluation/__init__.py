"""Evaluation protocol: scenarios, batched trials, metrics (paper Sec. VI)."""

from uasc_jax.evaluation.scenarios import SCENARIOS, Scenario, TrialSet, make_trial_rollout, trial_set

__all__ = ["SCENARIOS", "Scenario", "TrialSet", "make_trial_rollout", "trial_set"]
