"""Classic POMDP domains and the environment registry."""
from pomdpjax.envs.registry import (list_envs, list_exact_belief_envs, list_knowledge_envs,
                                    make, make_agent, make_belief, make_exact_belief,
                                    make_knowledge, register)
from pomdpjax.envs.tiger import make_tiger


def _exact(model):
    from pomdpjax.beliefs import Histogram

    return Histogram.from_model(model)


def _hist(key, model):
    return _exact(model)


register("tiger", make_tiger, belief=_hist, description="Tiger, listen noise 0.15, γ = 0.95",
         exact_belief=_exact)

# --- classic domains (see docs/envs.md) ---
from pomdpjax.envs import lightdark, loadunload, rocksample, tag  # noqa: E402
from pomdpjax.envs._beliefs import gaussian_lightdark, particles_1000  # noqa: E402

register("rocksample-{n}-{k}", rocksample.make_rocksample, belief=particles_1000,
         description="RockSample(n, k); standard layouts for 7-8 and 11-11, seeded otherwise",
         knowledge=rocksample.knowledge, exact_belief=rocksample.RockBelief.from_model)
register("tag", tag.make_tag, belief=tag.particle_belief,
         description="Tag (Pineau et al. 2003), 870 states, numbered as TagAvoid.pomdp",
         knowledge=tag.knowledge, exact_belief=_exact)
register("lightdark", lightdark.make_lightdark, belief=gaussian_lightdark,
         description="LightDark (Platt et al. 2010), continuous 2-D, discrete moves + stop")
register("loadunload", loadunload.make_loadunload, belief=_hist,
         description="Load/Unload (Meuleau et al. 1999), corridor of n=5 cells",
         exact_belief=_exact)

# --- multi-object search (see docs/mos.md): the environment starts at the world's
# true placements; the agent's belief is uniform over each target's cell ---
from pomdpjax.envs import mos  # noqa: E402


def _mos_belief(key, model):
    from pomdpjax.beliefs.objects import ObjectHistograms

    return ObjectHistograms.from_model(mos.agent(model))


def _mos_random(w, l, t, o, **kw):
    return mos.environment(mos.make_random_mos(w, l, t, o, **kw))


def _mos_example(n, **kw):
    return mos.environment(mos.make_mos(f"world{n}", **kw))


register("mos-{w}x{l}-{t}t-{o}o", _mos_random, belief=_mos_belief,
         description="pomdp-py's 2D multi-object search on its random_world(w, l, t, o) "
                     "after random.seed(seed) (seed=0)")
register("mos-world{n}", _mos_example, belief=_mos_belief,
         description="pomdp-py's 2D multi-object search, its example worlds world0..world3")

# --- 3D multi-object search (see docs/search3d.md): the environment starts at the world's
# true placements; the agent's belief is uniform over the free voxels for each target ---
from pomdpjax.envs import search3d  # noqa: E402


def _search3d_belief(key, model):
    from pomdpjax.beliefs.objects import ObjectHistograms

    return ObjectHistograms.from_model(search3d.agent(model))


def _search3d(n, k, **kw):
    return search3d.environment(search3d.make_search3d(n, k, **kw))


def _search3d_knowledge(model):
    from pomdpjax.envs.search3d import baselines

    return baselines.knowledge(model)


register("search3d-{n}n-{k}k", _search3d, belief=_search3d_belief, knowledge=_search3d_knowledge,
         description="3D multi-object search (Zheng et al., IROS 2021): n^3 voxels, k targets, "
                     "frustum camera (far plane 3 / 4 / 7 for n = 4 / 8 / 16), seeded (seed=0)")

# --- 3D search executed through MuJoCo MJX (the ``mjx`` extra; docs/search3d_mjx.md):
# physics runs the world, the agent plans on the abstract voxel model ---


def _mjx(size):
    def factory(**kw):
        from pomdpjax.envs import search3d_mjx

        return search3d_mjx.make_search3d_mjx(size, **kw)
    return factory


def _mjx_agent(env):
    from pomdpjax.envs import search3d_mjx

    return search3d_mjx.agent(env)


def _mjx_belief(key, model):
    """The agent's uniform prior, given the environment or the agent's model."""
    if not isinstance(model, search3d.Search3DPOMDP):
        model = _mjx_agent(model)
    return _search3d_belief(key, model)


for _size, _n in (("small", 4), ("large", 8)):
    register(f"search3d-mjx-{_size}", _mjx(_size), belief=_mjx_belief, agent=_mjx_agent,
             description=f"3D object search in a MuJoCo MJX scene ({_n}^3 voxels, mobile base, "
                         "torso, pan/tilt camera); the agent plans on the voxel model "
                         "(needs the mjx extra)")

# --- the POMCPOW paper's benchmark problems (see docs/continuous_envs.md); default
# beliefs: 1000 particles from the initial distribution (Simple Light Dark's exact
# belief: a Histogram over its 122 states) ---
from pomdpjax.envs import lasertag as _lasertag  # noqa: E402
from pomdpjax.envs import simple_lightdark as _simple_lightdark  # noqa: E402
from pomdpjax.envs import subhunt as _subhunt  # noqa: E402
from pomdpjax.envs import vdptag as _vdptag  # noqa: E402

register("lasertag", _lasertag.make_lasertag, belief=particles_1000,
         description="Laser Tag (DESPOT; LaserTag.jl's DESPOTEmu readings), 7 x 11 floor, "
                     "8 obstacles, 8 laser beams")
register("simple-lightdark", _simple_lightdark.make_simple_lightdark, belief=particles_1000,
         exact_belief=_exact,
         description="POMDPModels.jl's SimpleLightDark: integer line -60..60, light at 10, "
                     "continuous observation, γ = 0.95")
register("subhunt", _subhunt.make_subhunt, belief=particles_1000,
         description="SubHunt.jl: 20 x 20 sea, ping / engage, 8 continuous beam readings, "
                     "γ = 0.99")
register("vdptag", _vdptag.make_vdptag, belief=particles_1000,
         description="VDPTag2.jl with cardinal barriers: Van der Pol target, continuous "
                     "(angle, look) action, 8 continuous beam readings")
register("vdptag-{n}", lambda n, **kw: _vdptag.make_vdptag(num_angles=n, **kw),
         belief=particles_1000,
         description="VDP Tag with 2n discrete actions (n move angles, each with or without "
                     "the look), for discrete-action tree search")

__all__ = ["list_envs", "list_exact_belief_envs", "list_knowledge_envs", "make", "make_agent",
           "make_belief", "make_exact_belief", "make_knowledge", "register", "make_tiger"]
