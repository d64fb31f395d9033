"""Execute every notebook in ``notebooks/`` top to bottom and check its results.

Each notebook asserts its own checks in its cells (a failing ``assert`` fails the
test with the cell's traceback). A notebook may also print one line
``RESULTS_JSON {...}``; the test parses it and, for the notebooks it knows,
checks the values again against independent truth (hand Bayes, closed forms).

The kernel runs the interpreter that runs the tests (``sys.executable``), through a
kernel spec written to a temporary directory, so the notebook sees the same
installed ``pomdpjax``.
"""
from __future__ import annotations

import json
import math
import os
import sys
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")
pytest.importorskip("matplotlib")

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"
ALL = sorted(NOTEBOOKS.glob("*.ipynb"))
KERNEL = "pomdpjax-tests"


@pytest.fixture(scope="module")
def kernel_env(tmp_path_factory):
    """A kernel spec named :data:`KERNEL` that runs ``sys.executable``."""
    root = tmp_path_factory.mktemp("jupyter")
    spec_dir = root / "kernels" / KERNEL
    spec_dir.mkdir(parents=True)
    spec = {"argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
            "display_name": "pomdpjax tests", "language": "python"}
    (spec_dir / "kernel.json").write_text(json.dumps(spec))
    old = os.environ.get("JUPYTER_PATH")
    os.environ["JUPYTER_PATH"] = str(root) + (os.pathsep + old if old else "")
    yield
    if old is None:
        os.environ.pop("JUPYTER_PATH", None)
    else:
        os.environ["JUPYTER_PATH"] = old


def execute(path: Path, timeout: int = 600) -> "nbformat.NotebookNode":
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=timeout, kernel_name=KERNEL,
                                     resources={"metadata": {"path": str(path.parent)}})
    client.execute()
    return nb


def stdout_of(nb) -> str:
    return "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code"
                   for o in c.get("outputs", []) if o.get("output_type") == "stream")


def images_of(nb) -> list[bytes]:
    """The PNG images a notebook displayed inline (``display_data`` outputs)."""
    import base64

    return [base64.b64decode(o["data"]["image/png"]) for c in nb.cells if c.cell_type == "code"
            for o in c.get("outputs", []) if "image/png" in o.get("data", {})]


def results_of(nb) -> dict | None:
    lines = [ln for ln in stdout_of(nb).splitlines() if ln.startswith("RESULTS_JSON ")]
    return json.loads(lines[-1][len("RESULTS_JSON "):]) if lines else None


def check_01_tiger(res: dict, nb) -> None:
    # Hand Bayes after two growls on the left, computed here independently.
    want = 0.85**2 / (0.85**2 + 0.15**2)
    assert res["hand_two_left_growls"] == pytest.approx(want, abs=1e-12)
    assert res["histogram_two_left_growls"] == pytest.approx(want, abs=1e-6)
    # Closed-form expectations over 30 steps, γ = 0.95 (see the notebook's section 3).
    g = [0.95**t for t in range(30)]
    exact_random = sum(gt * (-1 / 3 + 2 / 3 * (10 - 100) / 2) for gt in g)
    exact_listen = sum(gt * (-6.5 if t % 3 == 2 else -1.0) for t, gt in enumerate(g))
    assert res["random_exact"] == pytest.approx(exact_random, rel=1e-9)
    assert res["listen_exact"] == pytest.approx(exact_listen, rel=1e-9)
    assert res["episodes"] >= 1000
    for name in ("random", "listen"):
        assert res[f"{name}_stderr"] > 0
        assert abs(res[f"{name}_mean"] - res[f"{name}_exact"]) < 4 * res[f"{name}_stderr"], name
    assert res["listen_mean"] > res["random_mean"] + 200
    # PO-UCT with the settings of the notebook's section 4 (reuse, depth 3,
    # c = R_max - R_min = 110): a good policy, far above listening twice.
    assert res["pouct_exploration_const"] == 110.0
    assert res["pouct_episodes"] >= 200
    assert 0 < res["pouct_stderr"] < 5
    assert res["pouct_mean"] > POUCT_THRESHOLD, res["pouct_mean"]
    assert res["pouct_mean"] > res["listen_mean"] + 4 * res["pouct_stderr"]
    # The figure is shown inline, as a PNG in the cell's outputs (no file).
    images = images_of(nb)
    assert images and all(img[:8] == b"\x89PNG\r\n\x1a\n" for img in images)
    assert max(len(img) for img in images) > 1000


#: The notebook's PO-UCT mean over 30 steps must beat this: always listening gets
#: -sum_t 0.95^t = -15.7 and listening twice then opening about -42.
POUCT_THRESHOLD = 0.0


def check_02_object_search(res: dict, nb) -> None:
    # The settings of the notebook's section 3, and normalised beliefs throughout.
    assert (res["episodes"], res["pouct_sims"], res["pouct_depth"]) == (16, 200, 10)
    assert res["pouct_exploration_const"] == 1000.0 and res["belief_sum_err"] < 1e-4
    # No policy earns more than one +1000 per target; searching beats random.
    for name in ("pouct", "greedy", "random"):
        assert res[f"{name}_mean"] <= 1000.0 * res["n_targets"], name
    assert res["greedy_found_frac"] >= 0.9 and res["pouct_found_frac"] >= 0.5
    floor = res["random_mean"] + 4 * res["random_stderr"]
    assert min(res["pouct_mean"], res["greedy_mean"]) > floor
    assert len(images_of(nb)) >= 4


def _frustum_voxels(n: int, robot, axis: int, sign: int, near: float, far: float,
                    fov_deg: float) -> list[int]:
    """Flat indices ``(z * n + y) * n + x`` of the voxels in a square frustum along
    ``sign`` times axis ``axis`` from ``robot``, by enumeration (no obstacles)."""
    import math

    tan_half = math.tan(math.radians(fov_deg) / 2)
    out = []
    for z in range(n):
        for y in range(n):
            for x in range(n):
                o = [x - robot[0], y - robot[1], z - robot[2]]
                depth = sign * o[axis]
                lateral = [abs(o[j]) for j in range(3) if j != axis]
                if near < depth < far and all(v < depth * tan_half for v in lateral):
                    out.append((z * n + y) * n + x)
    return out


def check_03_robot_search_3d(res: dict, nb) -> None:
    # The camera's view after "look -x" (direction 1), by enumeration of the frustum.
    assert res["obstacles"] == 0 and res["view_direction"] == 1
    want = _frustum_voxels(res["n"], res["robot"], 0, -1, res["near"], res["far"], res["fov"])
    assert res["view_voxels"] == sorted(want)
    # Bayes on paper after that look detected nothing: the in-view voxels scale by the
    # miss probability beta / (alpha + beta), the others share the rest.
    m, miss = len(want), res["beta"] / (res["alpha"] + res["beta"])
    z = (res["n_free"] - m) + m * miss
    assert res["after_look_in_view"] == pytest.approx(miss / z, rel=1e-4)
    assert res["after_look_out_view"] == pytest.approx(1.0 / z, rel=1e-5)
    # The settings of the notebook's section 3, and normalised beliefs throughout.
    assert (res["max_steps"], res["pouct_sims"], res["pouct_depth"]) == (40, 200, 10)
    assert res["pouct_exploration_const"] == 1000.0 and res["belief_sum_err"] < 1e-4
    k = res["n_targets"]
    for name in ("pouct_return", "greedy_mean", "random_mean"):
        assert res[name] <= 1000.0 * k, name          # at most one +1000 per target
    floor = res["random_mean"] + 4 * res["random_stderr"]
    assert res["greedy_all_found_frac"] == 1.0 or res["greedy_mean"] > floor
    assert res["pouct_found"] == k or res["pouct_return"] > floor
    assert res["episodes"] >= 16 and 0 <= res["mjx_frames"]
    if res["mjx_ran"]:
        assert 0 <= res["mjx_found"] <= res["mjx_targets"] and res["mjx_steps"] >= 1
    assert len(images_of(nb)) >= 5 + (res["mjx_frames"] > 0)


def check_04_gradient_planning(res: dict, nb) -> None:
    # The straight-line plan's final covariance, by the scalar Kalman recursion on paper
    # (start (2, 2), P = I; motion std 0.1; observation variance 0.5 (x - 5)^2 + 0.05^2).
    x, p = 2.0, 1.0
    for _ in range(res["horizon"]):
        x -= 2.0 / res["horizon"]
        pp = p + 0.1 ** 2
        r = 0.5 * (x - 5.0) ** 2 + 0.05 ** 2
        p = pp * r / (pp + r)
    assert res["straight_final_trace"] == pytest.approx(2 * p, rel=1e-3)
    assert res["plan_cost_final"] < 0.5 * res["plan_cost_initial"]
    assert res["plan_max_x"] > res["light_x"] - 0.5               # the detour to the light
    assert math.hypot(*res["plan_final_mean"]) < 0.5 * res["goal_radius"]
    assert res["plan_final_trace"] < 0.2 < res["straight_final_trace"]
    assert res["policy_cost_trained"] < 0.5 * res["policy_cost_untrained"]
    assert res["episodes"] >= 200
    for name in ("open_loop_receding", "feedback"):
        assert res[f"{name}_success"] > res["open_loop_fixed_success"] + 0.2, name
    assert len(images_of(nb)) >= 4


def check_05_ppo(res: dict, nb) -> None:
    t, r = res["tiger"], res["rocksample"]
    # the uniformly random policy's exact Tiger return over 100 steps: each step's
    # expected reward is (-1 - 100 + 10) / 3 whatever the state, discounted by 0.95
    exact_random = -(91.0 / 3.0) * (1.0 - 0.95 ** 100) / 0.05
    assert abs(t["random"]["mean"] - exact_random) < 4 * t["random"]["stderr"]
    for name in ("ppo", "full"):                  # the optimal value (19.37) bounds any policy
        assert t[name]["mean"] <= 19.37 + 4 * t[name]["stderr"] + 1e-6, name
    assert t["full"]["mean"] > 17.43 - 4 * t["full"]["stderr"] and t["full"]["episodes"] >= 1000
    assert t["ppo"]["mean"] > t["random"]["mean"] + 200
    assert t["train_last"] > t["train_first"] + 250
    assert r["ppo"]["mean"] > r["random"]["mean"]
    assert len(images_of(nb)) >= 1


CHECKS = {"01_tiger": check_01_tiger, "02_object_search": check_02_object_search,
          "03_robot_search_3d": check_03_robot_search_3d,
          "04_gradient_planning": check_04_gradient_planning, "05_ppo": check_05_ppo}


def test_notebooks_exist():
    assert (NOTEBOOKS / "01_tiger.ipynb") in ALL


@pytest.mark.slow
@pytest.mark.notebook
@pytest.mark.parametrize("path", ALL, ids=[p.stem for p in ALL])
def test_notebook_runs_top_to_bottom(path, kernel_env):
    nb = execute(path)
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
              if o.get("output_type") == "error"]
    assert not errors, errors
    res = results_of(nb)
    if path.stem in CHECKS:
        assert res is not None, f"{path.name} printed no RESULTS_JSON line"
        CHECKS[path.stem](res, nb)
