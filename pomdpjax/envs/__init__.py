"""Classic POMDP domains and the environment registry."""
from pomdpjax.envs.registry import list_envs, make, make_belief, register
from pomdpjax.envs.tiger import make_tiger


def _hist(key, model):
    from pomdpjax.beliefs import Histogram

    return Histogram.from_model(model)


register("tiger", make_tiger, belief=_hist, description="Tiger, listen noise 0.15, γ = 0.95")

__all__ = ["list_envs", "make", "make_belief", "register", "make_tiger"]
