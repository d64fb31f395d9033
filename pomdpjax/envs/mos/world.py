"""Multi-object search worlds: the text format, validation, example and random worlds.

A world is a grid of ``width`` columns (``x``, left to right) and ``length`` rows
(``y``, top to bottom: **north is y - 1**). The text format is pomdp-py's: one line
per row, one character per cell::

    r   the robot (any lower-case letter except ``x``; exactly one)
    x   an obstacle
    A-Z a target (the letter is its name; letters may repeat)
    .   free

Blank lines and surrounding spaces are ignored. After an optional line ``***`` come
sensor lines ``r: laser fov=90 ...`` (see :mod:`pomdpjax.envs.mos.sensors`); the
world keeps the sensor text of its robot. Targets are numbered in reading order
(row by row, left to right), pomdp-py's order of object ids.

A flat cell index is ``y * width + x``.
"""
from __future__ import annotations

import dataclasses
import random
from typing import Optional

__all__ = ["World", "parse_world", "random_world", "EXAMPLE_WORLDS", "world_from_name",
           "world_text"]

Cell = tuple[int, int]


@dataclasses.dataclass(frozen=True)
class World:
    """A host-side world (hashable; usable as a static field).

    Attributes:
      width, length: grid size (columns, rows), both >= 1.
      obstacles: ``(x, y)`` of each obstacle, in reading order.
      targets: ``(x, y)`` of each target, in reading order (target ``i`` is object ``i``).
      robot: ``(x, y)`` of the robot's start (it faces east, direction 0).
      target_names: one letter per target.
      sensor: the sensor text given with the world (``None`` when none).
    """

    width: int
    length: int
    obstacles: tuple[Cell, ...]
    targets: tuple[Cell, ...]
    robot: Cell
    target_names: tuple[str, ...] = ()
    sensor: Optional[str] = None

    def __post_init__(self) -> None:
        for name in ("width", "length"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"World: {name} must be an int >= 1, got {v!r}")
        object.__setattr__(self, "obstacles", tuple(tuple(int(c) for c in p) for p in self.obstacles))
        object.__setattr__(self, "targets", tuple(tuple(int(c) for c in p) for p in self.targets))
        object.__setattr__(self, "robot", tuple(int(c) for c in self.robot))
        if not self.target_names:
            object.__setattr__(self, "target_names", ("T",) * len(self.targets))
        if len(self.target_names) != len(self.targets):
            raise ValueError(f"World: target_names has {len(self.target_names)} names for "
                             f"{len(self.targets)} targets")
        if not self.targets:
            raise ValueError("World: targets must hold at least one (x, y) cell")
        self._check_cells()

    def _check_cells(self) -> None:
        seen: dict[Cell, str] = {}
        items = ([("robot", self.robot)] + [(f"obstacle {i}", p) for i, p in enumerate(self.obstacles)]
                 + [(f"target {i}", p) for i, p in enumerate(self.targets)])
        for what, p in items:
            if len(p) != 2:
                raise ValueError(f"World: {what} must be an (x, y) pair, got {p!r}")
            x, y = p
            if not (0 <= x < self.width and 0 <= y < self.length):
                raise ValueError(f"World: {what} at {p} is off the {self.width}x{self.length} grid "
                                 f"(expected 0 <= x < {self.width}, 0 <= y < {self.length})")
            if p in seen:
                raise ValueError(f"World: {what} at {p} shares its cell with {seen[p]}")
            seen[p] = what

    @property
    def num_cells(self) -> int:
        return self.width * self.length

    @property
    def num_targets(self) -> int:
        return len(self.targets)

    def cell_index(self, p: Cell) -> int:
        """Flat index ``y * width + x`` of ``p = (x, y)``."""
        return p[1] * self.width + p[0]


def _split_lines(text: str) -> tuple[list[tuple[int, str]], list[tuple[int, str]]]:
    """(world lines, sensor lines) as (1-based line number, stripped text)."""
    world, sensors, mode = [], [], "world"
    for n, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line:
            continue
        if line == "***":
            mode = "sensor"
        elif mode == "world":
            world.append((n, line))
        else:
            sensors.append((n, line))
    return world, sensors


def _robot_sensor(sensor_lines: list[tuple[int, str]], robot_char: str) -> Optional[str]:
    found = None
    for n, line in sensor_lines:
        head, sep, rest = line.partition(":")
        if not sep:
            raise ValueError(f"world: line {n}: a sensor line must read '<robot>: <sensor>', got {line!r}")
        if head.strip() != robot_char:
            raise ValueError(f"world: line {n}: sensor for unknown robot {head.strip()!r} "
                             f"(the robot is {robot_char!r})")
        found = rest.strip()
    return found


def parse_world(text: str) -> World:
    """Parse pomdp-py's world text (see the module docstring) into a :class:`World`.

    Raises:
      ValueError: naming the line and column of an unknown character, the line of a
        row of another width, and a world without a robot, with two robots or
        without targets.
    """
    if not isinstance(text, str):
        raise TypeError(f"world: expected a world string, got {type(text).__name__}")
    lines, sensor_lines = _split_lines(text)
    if not lines:
        raise ValueError("world: the world string has no grid lines")
    width = len(lines[0][1])
    obstacles, targets, names, robot, robot_char = [], [], [], None, None
    for y, (n, line) in enumerate(lines):
        if len(line) != width:
            raise ValueError(f"world: line {n}: row of width {len(line)}, expected {width} "
                             "(every row must be as wide as the first)")
        for x, c in enumerate(line):
            if c == "x":
                obstacles.append((x, y))
            elif c.isascii() and c.isupper():
                targets.append((x, y))
                names.append(c)
            elif c.isascii() and c.islower():
                if robot is not None:
                    raise ValueError(f"world: line {n}, column {x + 1}: a second robot {c!r} "
                                     f"(the first is at {robot}); one robot is supported")
                robot, robot_char = (x, y), c
            elif c != ".":
                raise ValueError(f"world: line {n}, column {x + 1}: unknown character {c!r} "
                                 "(expected '.', 'x', a lower-case robot or an upper-case target)")
    if robot is None:
        raise ValueError("world: no robot (a lower-case letter other than 'x')")
    if not targets:
        raise ValueError("world: no target (an upper-case letter)")
    return World(width, len(lines), tuple(obstacles), tuple(targets), robot, tuple(names),
                 _robot_sensor(sensor_lines, robot_char))


def world_text(world: World, robot_char: str = "r") -> str:
    """The grid of ``world`` in the text format (no sensor section)."""
    rows = [["."] * world.width for _ in range(world.length)]
    for x, y in world.obstacles:
        rows[y][x] = "x"
    for (x, y), c in zip(world.targets, world.target_names):
        rows[y][x] = c
    rows[world.robot[1]][world.robot[0]] = robot_char
    return "\n".join("".join(r) for r in rows)


def random_world(width: int, length: int, num_targets: int, num_obstacles: int,
                 seed: int = 0, robot_char: str = "r") -> str:
    """A random world string, the same as pomdp-py's ``random_world(width, length,
    num_targets, num_obstacles)`` after ``random.seed(seed)``: obstacles, then
    targets (``T``), then the robot, each on a free cell drawn by rejection with
    ``randrange(width)`` then ``randrange(length)`` from ``random.Random(seed)``.

    Raises:
      ValueError: non-positive sizes, negative counts, no target, or more objects
        than cells (pomdp-py loops forever there).
    """
    for name, v, low in (("width", width, 1), ("length", length, 1), ("num_targets", num_targets, 1),
                         ("num_obstacles", num_obstacles, 0)):
        if isinstance(v, bool) or not isinstance(v, int) or v < low:
            raise ValueError(f"random_world: {name} must be an int >= {low}, got {v!r}")
    if num_targets + num_obstacles + 1 > width * length:
        raise ValueError(f"random_world: {num_targets} targets + {num_obstacles} obstacles + the "
                         f"robot do not fit in {width}x{length} = {width * length} cells")
    rng = random.Random(seed)
    grid = [["."] * width for _ in range(length)]

    def place(char: str, count: int) -> None:
        placed = 0
        while placed < count:
            x = rng.randrange(0, width)
            y = rng.randrange(0, length)
            if grid[y][x] == ".":
                grid[y][x] = char
                placed += 1

    place("x", num_obstacles)
    place("T", num_targets)
    place(robot_char, 1)
    return "\n".join("".join(r) for r in grid)


#: pomdp-py's example worlds (``example_worlds.py``), by name.
EXAMPLE_WORLDS: dict[str, str] = {
    "world0": "rx...\n.x.xT\n.....",
    "world1": "rx.T...\n.x.....\n...xx..\n.......\n.xxx.T.\n.xxx...\n.......",
    "world2": "\n".join([".................", "................."]
                        + ["..xxxxxxxxxxxxx.."] * 7
                        + ["..xxxxxxxxTxxxx..", "..xxxxxxrxTxxxx..", "..xxxxxxxxTxxxx.."]
                        + ["..xxxxxxxxxxxxx.."] * 7
                        + [".................", "................."]),
    "world3": "\n".join([".................", "................."]
                        + ["..xxxxxxxxxxxxx.."] * 4
                        + ["..xxxTxxxxxxxxx..", "..xxxxxxxxxxxxx..", "..xxxx...xxxxxx..",
                           "..xxxx..xx.xxxx..", "..xxxx..r.Txxxx..", "..xxxx..xx.xxxx..",
                           "..xxxxxx..xxxxx..", "..xxxxTx..xxxxx.."]
                        + ["..xxxxxxxxxxxxx.."] * 5
                        + [".................", "................."]),
}


def world_from_name(name: str) -> World:
    """An example world by name (``world0`` .. ``world3``)."""
    if name not in EXAMPLE_WORLDS:
        raise ValueError(f"world: unknown example world {name!r}; expected one of "
                         f"{', '.join(sorted(EXAMPLE_WORLDS))}")
    return parse_world(EXAMPLE_WORLDS[name])
