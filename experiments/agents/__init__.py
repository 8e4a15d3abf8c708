"""The agents of the visual room: linear value learners on fixed-size feature vectors
(here) and the IncSFA-TD agent (:mod:`experiments.agents.incsfa_td`, imported by name:
it brings in the feature sources and the run-folder machinery)."""

from .value_learners import LSTD, LinearTD, make_value_learner

__all__ = ["LSTD", "LinearTD", "make_value_learner"]
