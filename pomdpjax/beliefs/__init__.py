"""Beliefs: one interface (``sample``, ``update``), many representations."""
from pomdpjax.beliefs.base import Belief
from pomdpjax.beliefs.gaussian import Gaussian, kalman_update
from pomdpjax.beliefs.histogram import Histogram
from pomdpjax.beliefs.particles import Particles
from pomdpjax.beliefs.weighted import WeightedParticles, systematic_resample

__all__ = ["Belief", "Gaussian", "Histogram", "Particles", "WeightedParticles",
           "kalman_update", "systematic_resample"]
