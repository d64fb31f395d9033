"""Default initial-belief factories ``(key, model) -> belief`` of the registered domains."""
from __future__ import annotations

from typing import Any

__all__ = ["particles_1000", "gaussian_lightdark", "DEFAULT_PARTICLES"]

#: Particle count of the default beliefs of the large discrete domains.
DEFAULT_PARTICLES = 1000


def particles_1000(key: Any, model: Any):
    """:class:`~pomdpjax.beliefs.Particles`, ``DEFAULT_PARTICLES`` draws of ``model.init_state``."""
    from pomdpjax.beliefs import Particles

    return Particles.from_model(key, model, DEFAULT_PARTICLES)


def gaussian_lightdark(key: Any, model: Any):
    """LightDark's :class:`~pomdpjax.beliefs.Gaussian` initial belief (``key`` unused)."""
    del key
    from pomdpjax.envs.lightdark import gaussian_belief

    return gaussian_belief(model)
