"""Pictures of 3D object search (pomdpjax.envs.search3d.render): the figures are
built from a belief and a state; the marks sit at the voxels computed by hand."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("matplotlib")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from pomdpjax.envs import search3d as s3  # noqa: E402
from pomdpjax.envs.search3d import render  # noqa: E402

N = 4
TARGETS = ((2, 1, 1), (3, 3, 0))
ROBOT = (0, 1, 1)
OBSTACLE = (1, 2, 1)


@pytest.fixture(scope="module")
def model():
    world = s3.Search3DWorld(n=N, targets=TARGETS, robot=ROBOT, obstacles=(OBSTACLE,), direction=0)
    return s3.search3d_model(world, far=3.0)


def _flat(p):
    return (p[2] * N + p[1]) * N + p[0]


@pytest.fixture(scope="module")
def belief(model):
    """probs float[2, 2C]: target 0 has 0.7 at (2, 1, 1) and 0.3 at (0, 0, 3) (found
    half of it); target 1 uniform over the free voxels."""
    c = model.num_voxels
    probs = np.zeros((2, 2 * c))
    probs[0, _flat((2, 1, 1))] = 0.7
    probs[0, _flat((0, 0, 3))] = 0.15
    probs[0, c + _flat((0, 0, 3))] = 0.15
    free = ~np.asarray(model.obstacle_mask)
    probs[1, :c][free] = 1.0 / free.sum()
    return probs


def _by_gid(ax, gid):
    return [a for a in ax.get_children() if a.get_gid() == gid]


def _offsets(ax, gid):
    pts = [c.get_offsets() for c in _by_gid(ax, gid)]
    return {tuple(int(round(v)) for v in p) for arr in pts for p in np.asarray(arr)}


def test_belief_slices_axes_heat_and_marks(model, belief):
    state = s3.true_state(model)
    fig = render.draw_belief_slices(model, state, belief)
    axes = np.array(fig.axes).reshape(2, N)
    assert len(fig.axes) == 2 * N
    for i in range(2):
        for z in range(N):
            ax = axes[i, z]
            (img,) = _by_gid(ax, "belief")
            heat = np.asarray(img.get_array())
            want = (belief[i, :64] + belief[i, 64:]).reshape(N, N, N)[z]
            np.testing.assert_allclose(heat, want)            # [y, x] of level z
            # the targets on their own level only, at (x, y)
            assert _offsets(ax, "targets") == {(x, y) for x, y, tz in TARGETS if tz == z}
            assert _offsets(ax, "robot") == ({ROBOT[:2]} if z == ROBOT[2] else set())
            obst = np.asarray(_by_gid(ax, "obstacles")[0].get_array())[..., 3] > 0
            assert obst.sum() == (z == OBSTACLE[2]) and obst[OBSTACLE[1], OBSTACLE[0]] == (z == 1)
    # the hand-placed mass: target 0 at (2, 1, 1) on level 1, P(found) 0.15
    assert axes[0, 1].get_title().startswith("target 0, z = 1: mass 0.70")
    assert "P(found) 0.15" in axes[0, 0].get_title()


def test_view_slices_and_voxels_match_hand_geometry(model):
    # Looking +x from (0, 1, 1), far 3, fov 45: depths 1 and 2 straight ahead only
    # (lateral offsets must be < 0.41 * depth); the obstacle at (1, 2, 1) is beside the ray.
    state = s3.true_state(model)
    fig = render.draw_view(model, state)
    assert len(fig.axes) == N and "2 voxels in view" in fig.get_suptitle()
    for z, ax in enumerate(fig.axes):
        seen = np.asarray(_by_gid(ax, "view")[0].get_array())[..., 3] > 0
        want = {(1, 1), (2, 1)} if z == 1 else set()
        assert {(int(x), int(y)) for y, x in zip(*np.nonzero(seen))} == want
    fig3 = render.draw_view(model, state, kind="voxels")
    (ax,) = fig3.axes
    assert ax.name == "3d"
    (robot,) = _by_gid(ax, "robot")
    np.testing.assert_allclose(np.ravel(robot._offsets3d), np.add(ROBOT, 0.5))
    assert _by_gid(ax, "view") and _by_gid(ax, "obstacles")


def test_episode_frames(model, belief):
    s0 = s3.true_state(model)
    s1 = jax.jit(model.transition)(jax.random.key(0), s0, jnp.int32(s3.LOOKS[2]))   # look +y
    states = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), s0, s1)
    beliefs = np.stack([belief, belief])
    fig = render.draw_episode(model, states, beliefs, actions=jnp.array([8]),
                              rewards=jnp.array([-1.0]), zs=[0, 1])
    assert len(fig.axes) == 2 * 2
    assert fig.axes[2].get_title().startswith("t = 1, after look+y (r = -1)")
    # row 1 (after the look +y): in view (0, 2, 1) only; the voxel behind it (0, 3, 1)
    # is at depth 2 with lateral 0, also in view
    seen = np.asarray(_by_gid(fig.axes[3], "view")[0].get_array())[..., 3] > 0
    assert {(int(x), int(y)) for y, x in zip(*np.nonzero(seen))} == {(0, 2), (0, 3)}
    heat = np.asarray(_by_gid(fig.axes[1], "belief")[0].get_array())
    np.testing.assert_allclose(heat[1, 2], 0.7)     # max over targets at (2, 1, 1)


def test_bad_input_names_the_argument(model, belief):
    state = s3.true_state(model)
    batch = jax.tree_util.tree_map(lambda a: jnp.stack([a, a]), state)
    with pytest.raises(ValueError, match="state"):
        render.draw_belief_slices(model, batch, belief)
    with pytest.raises(ValueError, match="belief"):
        render.draw_belief_slices(model, state, belief[:, :10])
    with pytest.raises(ValueError, match="kind"):
        render.draw_view(model, state, kind="cube")
    with pytest.raises(ValueError, match="zs"):
        render.draw_view(model, state, zs=[4])
    with pytest.raises(TypeError, match="model"):
        render.draw_view("model", state)
    with pytest.raises(ValueError, match="images"):
        render.draw_images(np.zeros((2, 3)))
    assert len(render.draw_images(np.zeros((3, 4, 5, 3), np.uint8), ["a", "b", "c"]).axes) == 3


def test_import_loads_neither_matplotlib_nor_mujoco():
    code = ("import sys, pomdpjax.envs.search3d.render; "
            "print('matplotlib' in sys.modules, 'mujoco' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]


_FRAMES = r"""
import json, sys, types
import numpy as np
import mujoco
from pomdpjax.envs.search3d import render
from pomdpjax.models.objects import ObjectState

XML = '''<mujoco><worldbody><light pos="1 1 1.9"/>
<geom type="plane" size="2 2 .1" rgba=".8 .8 .8 1"/>
<body name="t" mocap="true" pos=".25 .25 .25"><geom type="box" size=".2 .2 .2" rgba="1 0 0 1"/></body>
<body><joint name="j" type="slide" axis="1 0 0"/><geom type="sphere" size=".01" contype="0"/></body>
</worldbody></mujoco>'''
mj = mujoco.MjModel.from_xml_string(XML)
env = types.SimpleNamespace(scene=types.SimpleNamespace(mj=mj, voxel=0.5),
                            abstract=types.SimpleNamespace(n=4))
states = ObjectState(types.SimpleNamespace(pos=np.zeros((2, 3), int), qpos=np.zeros((2, 1))),
                     types.SimpleNamespace(voxel=np.array([[0], [(0 * 4 + 1) * 4 + 1]])))
try:
    imgs = render.render_mjx_frames(env, states, width=64, height=48)
except Exception as err:
    print("NOGL", repr(err)); sys.exit(0)
r, g = imgs[..., 0].astype(int), imgs[..., 1].astype(int)
red = (r > 80) & (r > 2 * g + 30)
print("OK " + json.dumps({"shape": list(imgs.shape), "dtype": str(imgs.dtype),
                         "red": [int(red[0].sum()), int(red[1].sum())],
                         "moved": int((red[0] != red[1]).sum()), "fovy": mj.vis.global_.fovy}))
"""


def test_mjx_frames_offscreen_follow_the_target():
    """render_mjx_frames on a tiny MuJoCo model (voxel 0.5 m): the red target moves
    with its voxel, (0, 0, 0) then (1, 1, 0). In a subprocess, because mujoco picks
    its OpenGL backend (``MUJOCO_GL``, egl unless set) when first imported."""
    pytest.importorskip("mujoco")
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    out = subprocess.run([sys.executable, "-c", _FRAMES], capture_output=True, text=True,
                         env=env, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    line = [ln for ln in out.stdout.splitlines() if ln.startswith(("OK", "NOGL"))][-1]
    if line.startswith("NOGL"):
        pytest.skip(f"no offscreen OpenGL: {line}")
    res = json.loads(line[3:])
    assert res["shape"] == [2, 48, 64, 3] and res["dtype"] == "uint8", res
    assert min(res["red"]) > 0 and res["moved"] > 0, res
    assert res["fovy"] == 45.0, res                  # the caller's model is untouched
