# Two commands do all the set-up on a bare machine with Python >= 3.11:
#   make demo   - the main job: a batch evaluation on an embedded default problem
#   make test   - the test suite
VENV ?= .venv
PY := $(VENV)/bin/python
PYTHON ?= python3

# Offscreen rendering of the MJX scenes (MuJoCo's EGL backend, Mesa): installed from
# the distribution's packages where apt-get runs as root and they are missing.
GL_PKGS := libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1
# ROS 1 for pomdpjax.ros (docs/ros.md): roscore, rospy and std_msgs from the distribution
# (Debian), installed the same way; optional: where they are missing tests/test_ros.py skips.
# The venv sees them through a .pth that appends Debian's dist-packages after its own
# site-packages, so the venv's numpy and jax win.
ROS_PKGS := ros-core python3-rospy python3-std-msgs
DEBIAN_PY := /usr/lib/python3/dist-packages

$(VENV)/.installed: pyproject.toml
	@if command -v apt-get >/dev/null && [ "$$(id -u)" = 0 ] && ! dpkg -s $(GL_PKGS) >/dev/null 2>&1; then \
	    apt-get update -qq && apt-get install -y -qq --no-install-recommends $(GL_PKGS); fi
	@if command -v apt-get >/dev/null && [ "$$(id -u)" = 0 ] && ! dpkg -s $(ROS_PKGS) >/dev/null 2>&1; then \
	    (apt-get update -qq && apt-get install -y -qq --no-install-recommends $(ROS_PKGS)) \
	    || echo "make: ROS packages ($(ROS_PKGS)) not installed: pomdpjax.ros is unavailable"; fi
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[dev,notebooks,mjx]"
	@# after pip, so that pip never takes a Debian package for an installed requirement
	@if [ -d $(DEBIAN_PY)/rospy ]; then \
	    echo $(DEBIAN_PY) > "$$($(PY) -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')/debian-ros.pth"; fi
	touch $@

.PHONY: install demo test bench
install: $(VENV)/.installed

demo: $(VENV)/.installed
	$(PY) -m pomdpjax eval --env rocksample-7-8 --solver pomcp --num-sims 100 --max-depth 30 \
	    --exploration-const 5 --rollout knowledge --episodes 200 --max-steps 100

test: $(VENV)/.installed
	$(PY) -m pytest -q -n 2 --dist worksteal --durations=20

bench: $(VENV)/.installed
	$(PY) benchmarks/beliefs.py
	$(PY) benchmarks/evaluate.py
