"""3D object-search worlds: a host-side description, validation, seeded random worlds.

A world is ``n x n x n`` voxels (``x``, ``y``, ``z``, each ``0..n-1``; ``z`` up) with
static obstacle voxels, ``k`` static targets (one voxel each) and the robot's start
voxel and camera direction. A flat voxel index is ``(z * n + y) * n + x``.
"""
from __future__ import annotations

import dataclasses

import numpy as np

__all__ = ["Search3DWorld", "random_world", "IROS_FAR", "default_far"]

Voxel = tuple[int, int, int]

#: The far plane of Zheng et al. (IROS 2021) per grid size ``n``.
IROS_FAR = {4: 3.0, 8: 4.0, 16: 7.0}


def default_far(n: int) -> float:
    """:data:`IROS_FAR` of the nearest listed grid size (ties to the smaller)."""
    best = min(IROS_FAR, key=lambda m: (abs(m - n), m))
    return IROS_FAR[best]


def _int(v, name: str, low: int) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < low:
        raise ValueError(f"search3d: {name} must be an int >= {low}, got {v!r}")
    return int(v)


@dataclasses.dataclass(frozen=True)
class Search3DWorld:
    """A host-side world (hashable: usable as a static field).

    Attributes:
      n: grid size (>= 1).  targets: ``(x, y, z)`` of each target (at least one).
      robot: the robot's start voxel.  obstacles: ``(x, y, z)`` of each obstacle.
      direction: the camera's start direction (0..5, see ``camera.DIRECTIONS``).

    Raises:
      ValueError: naming the field: a voxel outside the world, a target or the
        robot inside an obstacle, two targets in one voxel, a bad ``n`` or
        ``direction``.
    """

    n: int
    targets: tuple[Voxel, ...]
    robot: Voxel
    obstacles: tuple[Voxel, ...] = ()
    direction: int = 0

    def __post_init__(self) -> None:
        _int(self.n, "n", 1)
        _int(self.direction, "direction", 0)
        if self.direction > 5:
            raise ValueError(f"search3d: direction must be in 0..5, got {self.direction!r}")
        fix = lambda ps: tuple(tuple(int(c) for c in p) for p in ps)  # noqa: E731
        object.__setattr__(self, "targets", fix(self.targets))
        object.__setattr__(self, "obstacles", fix(self.obstacles))
        object.__setattr__(self, "robot", tuple(int(c) for c in self.robot))
        if not self.targets:
            raise ValueError("search3d: targets must hold at least one (x, y, z) voxel")
        items = ([("robot", self.robot)] + [(f"obstacles[{i}]", p) for i, p in enumerate(self.obstacles)]
                 + [(f"targets[{i}]", p) for i, p in enumerate(self.targets)])
        for what, p in items:
            if len(p) != 3 or not all(0 <= c < self.n for c in p):
                raise ValueError(f"search3d: {what} at {p} is outside the {self.n}x{self.n}x{self.n} "
                                 f"world (expected 0 <= x, y, z < {self.n})")
        walls = set(self.obstacles)
        seen: dict[Voxel, str] = {}
        for what, p in items[:1] + items[1 + len(self.obstacles):]:
            if p in walls:
                raise ValueError(f"search3d: {what} at {p} is inside an obstacle")
            if what != "robot":
                if p in seen:
                    raise ValueError(f"search3d: {seen[p]} and {what} share the voxel {p}")
                seen[p] = what

    @property
    def num_voxels(self) -> int:
        return self.n ** 3

    @property
    def num_targets(self) -> int:
        return len(self.targets)

    def index(self, p: Voxel) -> int:
        """Flat index ``(z * n + y) * n + x`` of ``p = (x, y, z)``."""
        return (p[2] * self.n + p[1]) * self.n + p[0]


def random_world(n: int, k: int, num_obstacles: int = 0, seed: int = 0) -> Search3DWorld:
    """A seeded random world: ``num_obstacles`` obstacles, ``k`` targets and the robot
    on distinct voxels (one ``numpy.random.default_rng(seed).permutation`` of the
    voxels, taken in that order), the camera facing +x.

    Raises:
      ValueError: a bad size or count, or more objects than voxels.
    """
    n = _int(n, "n", 1)
    k = _int(k, "k", 1)
    num_obstacles = _int(num_obstacles, "num_obstacles", 0)
    if k + num_obstacles + 1 > n ** 3:
        raise ValueError(f"search3d: {k} targets + {num_obstacles} obstacles + the robot do not "
                         f"fit in {n}x{n}x{n} = {n ** 3} voxels")
    order = np.random.default_rng(int(seed)).permutation(n ** 3)
    xyz = [(int(v % n), int(v // n % n), int(v // (n * n))) for v in order[:k + num_obstacles + 1]]
    return Search3DWorld(n, tuple(xyz[num_obstacles:num_obstacles + k]), xyz[-1],
                         tuple(xyz[:num_obstacles]), 0)
