"""Scenario generators: pure functions from a PRNG key to a :class:`Layout`.

A scenario is a small frozen object (jumanji-style generator) holding every constant of
the layout; the environment calls it on each reset. All shapes are static: a scenario
has ``num_slots`` robot slots (``num_robots`` of them active), ``num_segments`` line
obstacles and ``num_discs`` static disc obstacles, each with a validity mask, so one
compiled program serves every draw. Infeasible settings raise
:class:`~rvojax.validation.ConfigError` when the scenario is constructed.

Coordinates are metres in the world frame, headings radians in ``(-pi, pi]``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Sequence
from typing import Any, Protocol

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from rvojax.validation import ConfigError, check_finite_array, check_range, is_concrete_number

Array = jax.Array

# Inactive robot slots are parked far outside any arena, 10 m apart, so even code that
# forgot the active mask would see no interaction with them.
_PARK_ORIGIN = 1.0e4
_PARK_SPACING = 10.0

# Bounds of the scenario constants. Every coordinate of an arena stays within
# MAX_EXTENT of the origin, far from the parked slots; bodies are at most MAX_BODY_RADIUS.
MAX_ROBOTS = 1024
MAX_EXTENT = 1000.0
MAX_BODY_RADIUS = 10.0


@struct.dataclass
class Layout:
    """Initial configuration of one episode.

    Attributes:
      start: ``(N, 2)`` start positions (m).
      goal: ``(N, 2)`` goal positions (m).
      heading: ``(N,)`` initial headings (rad).
      radius: ``(N,)`` body radii (m).
      active: ``(N,)`` bool, which robot slots take part.
      segment: ``(S, 2, 2)`` static line obstacles ``[[x0, y0], [x1, y1]]`` (m).
      segment_mask: ``(S,)`` bool.
      disc_position: ``(M, 2)`` centres of static disc obstacles (m).
      disc_radius: ``(M,)`` radii of static disc obstacles (m).
      disc_mask: ``(M,)`` bool.
    """

    start: Array
    goal: Array
    heading: Array
    radius: Array
    active: Array
    segment: Array
    segment_mask: Array
    disc_position: Array
    disc_radius: Array
    disc_mask: Array

    @property
    def num_slots(self) -> int:
        return self.start.shape[-2]

    def padded(self, num_slots: int, num_segments: int, num_discs: int) -> Layout:
        """The same layout with extra inactive robot slots and masked obstacles appended."""
        extra = num_slots - self.num_slots
        extra_seg = num_segments - self.segment.shape[-3]
        extra_disc = num_discs - self.disc_position.shape[-2]
        if min(extra, extra_seg, extra_disc) < 0:
            raise ConfigError("Layout.padded: cannot shrink a layout")
        park = _parking(self.num_slots, num_slots)
        return Layout(
            start=jnp.concatenate([self.start, park]),
            goal=jnp.concatenate([self.goal, park]),
            heading=jnp.concatenate([self.heading, jnp.zeros(extra)]),
            radius=jnp.concatenate([self.radius, jnp.full(extra, self.radius[0])]),
            active=jnp.concatenate([self.active, jnp.zeros(extra, bool)]),
            segment=jnp.concatenate([self.segment, jnp.zeros((extra_seg, 2, 2))]),
            segment_mask=jnp.concatenate([self.segment_mask, jnp.zeros(extra_seg, bool)]),
            disc_position=jnp.concatenate([self.disc_position, jnp.zeros((extra_disc, 2))]),
            disc_radius=jnp.concatenate([self.disc_radius, jnp.zeros(extra_disc)]),
            disc_mask=jnp.concatenate([self.disc_mask, jnp.zeros(extra_disc, bool)]),
        )


def _parking(first: int, stop: int) -> Array:
    index = jnp.arange(first, stop, dtype=jnp.float32)
    return jnp.stack([_PARK_ORIGIN + _PARK_SPACING * index, jnp.full_like(index, _PARK_ORIGIN)], -1)


def make_layout(
    start: Array,
    goal: Array,
    heading: Array,
    radius: float | Array,
    num_slots: int,
    segment: Array | None = None,
    disc_position: Array | None = None,
    disc_radius: Array | None = None,
) -> Layout:
    """Assemble a :class:`Layout` of ``num_slots`` slots from the active robots' arrays."""
    n = start.shape[0]
    segment = jnp.zeros((0, 2, 2)) if segment is None else jnp.asarray(segment, jnp.float32)
    disc_position = (
        jnp.zeros((0, 2)) if disc_position is None else jnp.asarray(disc_position, jnp.float32)
    )
    disc_radius = jnp.zeros((0,)) if disc_radius is None else jnp.asarray(disc_radius, jnp.float32)
    layout = Layout(
        start=jnp.asarray(start, jnp.float32),
        goal=jnp.asarray(goal, jnp.float32),
        heading=jnp.asarray(heading, jnp.float32),
        radius=jnp.broadcast_to(jnp.asarray(radius, jnp.float32), (n,)),
        active=jnp.ones(n, bool),
        segment=segment,
        segment_mask=jnp.ones(segment.shape[0], bool),
        disc_position=disc_position,
        disc_radius=disc_radius,
        disc_mask=jnp.ones(disc_position.shape[0], bool),
    )
    return layout.padded(num_slots, segment.shape[0], disc_position.shape[0])


class Scenario(Protocol):
    """What the environment needs from a scenario generator."""

    @property
    def num_slots(self) -> int: ...

    @property
    def num_segments(self) -> int: ...

    @property
    def num_discs(self) -> int: ...

    def __call__(self, key: Array) -> Layout: ...


def _random_headings(key: Array, n: int) -> Array:
    return jax.random.uniform(key, (n,), minval=-jnp.pi, maxval=jnp.pi)


def _check_slots(owner: str, num_robots: int, num_slots: int | None) -> None:
    check_range(owner, "num_robots", num_robots, 1, MAX_ROBOTS, integer=True)
    if num_slots is not None:
        check_range(owner, "slots", num_slots, 1, MAX_ROBOTS, integer=True)
        if num_slots < num_robots:
            raise ConfigError(f"{owner}.slots = {num_slots} must be >= num_robots = {num_robots}")


def _check_lengths(owner: str, config: object, names: tuple[str, ...]) -> None:
    """Each named field is a length in ``(0, MAX_EXTENT]`` m."""
    for name in names:
        check_range(owner, name, getattr(config, name), 0.0, MAX_EXTENT, low_open=True)


def _check_body_radius(owner: str, body_radius: float) -> None:
    check_range(owner, "body_radius", body_radius, 0.0, MAX_BODY_RADIUS, low_open=True)


@dataclasses.dataclass(frozen=True)
class CircleScenario:
    """Robots evenly spaced on a circle, each heading for the antipodal point.

    Attributes:
      num_robots: active robots.
      radius: circle radius (m); the paper's 9 m x 9 m arena has radius 4.
      body_radius: robot body radius (m).
      random_rotation: rotate the whole ring by a uniform random angle at each reset
        (the authors never re-randomise starts; rvojax training turns this on).
      position_jitter: uniform start and goal noise per axis (m), for training diversity.
      min_robots: if set, each reset draws the robot count uniformly from
        ``[min_robots, num_robots]`` and spaces that many evenly on the ring (the other
        slots stay inactive), so one compiled program trains on a range of crowd sizes.
      slots: robot slots (>= num_robots; default num_robots).
    """

    num_robots: int = 10
    radius: float = 4.0
    body_radius: float = 0.2
    random_rotation: bool = False
    position_jitter: float = 0.0
    min_robots: int | None = None
    slots: int | None = None

    def __post_init__(self) -> None:
        owner = "CircleScenario"
        _check_slots(owner, self.num_robots, self.slots)
        _check_lengths(owner, self, ("radius",))
        _check_body_radius(owner, self.body_radius)
        check_range(owner, "position_jitter", self.position_jitter, 0.0, MAX_EXTENT)
        if self.min_robots is not None:
            check_range(owner, "min_robots", self.min_robots, 1, self.num_robots, integer=True)
        if self.num_robots > 1:
            gap = 2.0 * self.radius * math.sin(math.pi / self.num_robots)
            worst = gap - 2.0 * math.sqrt(2.0) * self.position_jitter
            if worst <= 2.0 * self.body_radius:
                raise ConfigError(
                    f"CircleScenario: {self.num_robots} robots of radius {self.body_radius} m "
                    f"overlap on a circle of radius {self.radius} m (neighbour gap {gap:.3f} m, "
                    f"{worst:.3f} m after jitter; need > {2 * self.body_radius} m). "
                    "Use a larger radius, fewer robots or less jitter."
                )

    @property
    def num_slots(self) -> int:
        return self.slots or self.num_robots

    @property
    def num_segments(self) -> int:
        return 0

    @property
    def num_discs(self) -> int:
        return 0

    def __call__(self, key: Array) -> Layout:
        k_rot, k_head, k_jit, k_count = jax.random.split(key, 4)
        n = self.num_robots
        count = (
            n
            if self.min_robots is None
            else jax.random.randint(k_count, (), self.min_robots, n + 1)
        )
        offset = jax.random.uniform(k_rot, (), maxval=2 * jnp.pi) if self.random_rotation else 0.0
        angle = offset + 2.0 * jnp.pi * jnp.arange(n) / count
        start = self.radius * jnp.stack([jnp.cos(angle), jnp.sin(angle)], -1)
        goal = -start
        if self.position_jitter > 0:
            noise = jax.random.uniform(
                k_jit, (2, n, 2), minval=-self.position_jitter, maxval=self.position_jitter
            )
            start, goal = start + noise[0], goal + noise[1]
        layout = make_layout(
            start, goal, _random_headings(k_head, n), self.body_radius, self.num_slots
        )
        return layout if self.min_robots is None else _keep_robots(layout, count)


def _keep_robots(layout: Layout, count: Array) -> Layout:
    """``layout`` with the robots from slot ``count`` on parked like padding slots."""
    used = jnp.arange(layout.num_slots) < count
    park = _parking(0, layout.num_slots)
    return layout.replace(
        start=jnp.where(used[:, None], layout.start, park),
        goal=jnp.where(used[:, None], layout.goal, park),
        active=layout.active & used,
    )


def _lattice_capacity(size: float, min_distance: float) -> int:
    per_side = math.floor(size / min_distance + 1e-9) + 1
    return per_side * per_side


# The authors' random test world samples starts and goals in a 9 m square
# (``policy_test/policy_test_world.yaml``: ``square: [0, 0, 9, 9]``); the paper says 10 m.
AUTHORS_RANDOM_SIZE = 9.0


@dataclasses.dataclass(frozen=True)
class RandomScenario:
    """Starts and goals uniform in a square, every pair of the ``2N`` points at least
    ``min_distance`` apart, drawn anew at each reset; optionally static disc obstacles
    among them.

    Points are placed one at a time by rejection sampling with a fixed budget of
    ``candidates`` uniform draws per point on average. In the rare case that the budget
    runs out (never seen in 1024 draws of 20 robots with the defaults), the whole draw
    falls back to a jittered lattice that satisfies the spacing by construction, so the
    constraint always holds.

    With ``discs > 0`` the disc centres are drawn as further points of the same set, so
    every start and goal is at least ``min_distance`` from every disc centre, hence more
    than ``body_radius`` clear of every disc (the radii are below ``min_distance -
    body_radius``): no robot starts touching a disc or has its goal inside one. Discs
    may touch each other; a robot may find its way between two of them blocked.

    Attributes:
      num_robots: active robots.
      size: side of the square (m), centred on the origin.
      min_distance: minimum distance between any two of the 2N start/goal points (and
        disc centres) (m).
      body_radius: robot body radius (m).
      candidates: uniform draws per point in the rejection stream.
      discs: static disc obstacles per episode.
      disc_radius: ``(low, high)``: each disc's radius is uniform in it (m).
      slots: robot slots (>= num_robots).
      parked: at most this many robots start parked on their goals (0 to
        ``num_robots - 1``; 0: none, the protocol's scenario).
    """

    num_robots: int = 10
    size: float = 10.0
    min_distance: float = 1.0
    body_radius: float = 0.2
    candidates: int = 6
    discs: int = 0
    disc_radius: tuple[float, float] = (0.2, 0.5)
    slots: int | None = None
    parked: int = 0

    def __post_init__(self) -> None:
        owner = "RandomScenario"
        _check_slots(owner, self.num_robots, self.slots)
        check_range(owner, "parked", self.parked, 0, self.num_robots - 1, integer=True)
        _check_lengths(owner, self, ("size",))
        _check_body_radius(owner, self.body_radius)
        check_range(owner, "candidates", self.candidates, 1, 4096, integer=True)
        check_range(
            owner,
            "min_distance",
            self.min_distance,
            2.0 * self.body_radius,
            MAX_EXTENT,
            low_open=True,
        )
        check_range(owner, "discs", self.discs, 0, MAX_ROBOTS, integer=True)
        if self.discs:
            self._check_disc_radius(owner)
        capacity = _lattice_capacity(self.size, self.min_distance)
        if self.num_points > capacity:
            raise ConfigError(
                f"RandomScenario: {self.num_points} start/goal points (and disc centres) at "
                f"least {self.min_distance} m apart cannot be guaranteed in a {self.size} m "
                f"square (at most {capacity} on the spacing lattice, i.e. num_robots <= "
                f"{(capacity - self.discs) // 2} with {self.discs} discs). Use a larger size, "
                "a smaller min_distance, fewer robots or fewer discs."
            )

    def _check_disc_radius(self, owner: str) -> None:
        radius = self.disc_radius
        pair = isinstance(radius, (tuple, list)) and len(radius) == 2
        if not pair or not all(is_concrete_number(r) for r in radius):
            raise ConfigError(f"{owner}.disc_radius must be a (low, high) pair, got {radius!r}")
        radius = (float(radius[0]), float(radius[1]))
        object.__setattr__(self, "disc_radius", radius)
        limit = self.min_distance - self.body_radius
        check_range(owner, "disc_radius[0]", radius[0], 0.0, limit, low_open=True, high_open=True)
        check_range(owner, "disc_radius[1]", radius[1], radius[0], limit, high_open=True)

    @property
    def num_points(self) -> int:
        """Points drawn per reset: starts, goals and disc centres."""
        return 2 * self.num_robots + self.discs

    @property
    def num_slots(self) -> int:
        return self.slots or self.num_robots

    @property
    def num_segments(self) -> int:
        return 0

    @property
    def num_discs(self) -> int:
        return self.discs

    def sample_points(self, key: Array) -> Array:
        """``(num_points, 2)`` points in the square, pairwise at least ``min_distance``
        apart (``num_points = 2N + discs``).

        Random sequential addition over a stream of ``candidates * num_points`` draws:
        each draw is kept iff it keeps the spacing to the points kept before it, which is
        exactly per-point rejection sampling with a bounded number of tries.
        """
        count = self.num_points
        half = 0.5 * self.size
        min_sq = self.min_distance**2
        k_stream, k_fallback = jax.random.split(key)
        stream = jax.random.uniform(
            k_stream, (self.candidates * count, 2), minval=-half, maxval=half
        )
        slot = jnp.arange(count)

        def offer(m, carry):
            points, kept = carry
            candidate = stream[m]
            gap_sq = jnp.sum((points - candidate) ** 2, -1)
            ok = jnp.all((gap_sq >= min_sq) | (slot >= kept)) & (kept < count)
            points = jnp.where(ok & (slot == kept)[:, None], candidate, points)
            return points, kept + ok.astype(kept.dtype)

        points, kept = jax.lax.fori_loop(
            0, stream.shape[0], offer, (jnp.zeros((count, 2)), jnp.zeros((), jnp.int32))
        )
        return jnp.where(kept == count, points, self._lattice_points(k_fallback))

    def _lattice_points(self, key: Array) -> Array:
        per_side = math.floor(self.size / self.min_distance + 1e-9) + 1
        spacing = self.size / max(per_side - 1, 1)
        k_perm, k_jit = jax.random.split(key)
        cells = jax.random.permutation(k_perm, per_side * per_side)[: self.num_points]
        grid = jnp.stack([cells % per_side, cells // per_side], -1).astype(jnp.float32)
        points = -0.5 * self.size + spacing * grid
        slack = 0.5 * max(spacing - self.min_distance, 0.0)
        points = points + jax.random.uniform(k_jit, points.shape, minval=-slack, maxval=slack)
        return jnp.clip(points, -0.5 * self.size, 0.5 * self.size)

    def __call__(self, key: Array) -> Layout:
        k_points, k_head = jax.random.split(key)
        points = self.sample_points(k_points)
        n = self.num_robots
        start, goal = points[:n], points[n : 2 * n]
        if self.parked:
            count = jax.random.randint(jax.random.fold_in(key, 2), (), 0, self.parked + 1)
            start = jnp.where((jnp.arange(n) < count)[:, None], goal, start)
        disc_radius = None
        if self.discs:
            low, high = self.disc_radius
            k_radius = jax.random.fold_in(key, 1)
            disc_radius = jax.random.uniform(k_radius, (self.discs,), minval=low, maxval=high)
        return make_layout(
            start,
            goal,
            _random_headings(k_head, n),
            self.body_radius,
            self.num_slots,
            disc_position=points[2 * n :] if self.discs else None,
            disc_radius=disc_radius,
        )


@dataclasses.dataclass(frozen=True)
class CorridorScenario:
    """Two facing groups in a corridor between two walls, each group heading for the
    other's end.

    The corridor runs along x, walls at ``y = +-width/2`` from ``x = -length/2`` to
    ``length/2``. Each group stands in ranks across the corridor, ``spacing`` apart, the
    first rank at ``|x| = row_offset``; the left group (``ceil(N/2)`` robots) faces +x and
    the right group faces -x. The goal slots are the mirror images of the group's start
    slots (``x -> -x``): without ``shuffle_goals`` each robot heads for its own mirror
    image, with it for a uniformly random one of its group's (a random robot order, so
    paths cross inside a group too).

    The randomness a protocol needs comes from ``position_jitter`` (independent uniform
    noise on every start and goal), ``shuffle_goals`` and ``width_jitter`` (the walls
    moved apart by a uniform amount in ``[0, width_jitter]`` at each reset; the ranks
    stay placed for ``width``). With none of them every reset gives the same layout.

    Attributes:
      num_robots: active robots.
      length: wall length (m).
      width: distance between the walls (m), the narrowest with ``width_jitter``.
      row_offset: ``|x|`` of each group's front rank (m).
      spacing: distance between robots in a rank and between ranks (m).
      wall_clearance: minimum distance from a start slot to a wall (m).
      body_radius: robot body radius (m).
      position_jitter: uniform start and goal noise per axis (m).
      shuffle_goals: give each robot a random goal slot of its group.
      width_jitter: the corridor's extra width, uniform in ``[0, width_jitter]`` (m).
      min_robots: if set, each reset draws the robot count uniformly from
        ``[min_robots, num_robots]`` and lines up that many (the other slots stay
        inactive), as :class:`CircleScenario` does.
      slots: robot slots (>= num_robots).
    """

    num_robots: int = 8
    length: float = 12.0
    width: float = 4.0
    row_offset: float = 3.5
    spacing: float = 1.0
    wall_clearance: float = 0.5
    body_radius: float = 0.2
    position_jitter: float = 0.0
    shuffle_goals: bool = False
    width_jitter: float = 0.0
    min_robots: int | None = None
    slots: int | None = None

    def __post_init__(self) -> None:
        owner = "CorridorScenario"
        _check_slots(owner, self.num_robots, self.slots)
        _check_lengths(owner, self, ("length", "width", "row_offset", "spacing", "wall_clearance"))
        _check_body_radius(owner, self.body_radius)
        check_range(owner, "position_jitter", self.position_jitter, 0.0, MAX_EXTENT)
        check_range(owner, "width_jitter", self.width_jitter, 0.0, MAX_EXTENT)
        if not isinstance(self.shuffle_goals, (bool, np.bool_)):
            raise ConfigError(
                f"{owner}.shuffle_goals must be True or False, got {self.shuffle_goals!r}"
            )
        if self.min_robots is not None:
            check_range(owner, "min_robots", self.min_robots, 1, self.num_robots, integer=True)
        jitter = self.position_jitter
        # Two slots' noise moves them together by at most sqrt(2) * jitter each.
        closest = self.spacing - 2.0 * math.sqrt(2.0) * jitter
        if closest <= 2 * self.body_radius:
            raise ConfigError(
                f"CorridorScenario.spacing = {self.spacing} must exceed twice body_radius "
                f"({2 * self.body_radius}) plus the jitter's 2*sqrt(2)*position_jitter "
                f"({2.0 * math.sqrt(2.0) * jitter:.3f})"
            )
        if self.num_robots > 1 and self.row_offset - math.sqrt(2.0) * jitter <= self.body_radius:
            raise ConfigError(
                f"CorridorScenario.row_offset = {self.row_offset} must exceed body_radius "
                f"({self.body_radius}) plus sqrt(2)*position_jitter: the two front ranks "
                "face each other at x = +-row_offset and would overlap"
            )
        if self.wall_clearance - jitter <= self.body_radius:
            raise ConfigError(
                f"CorridorScenario.wall_clearance = {self.wall_clearance} must exceed "
                f"body_radius ({self.body_radius}) plus position_jitter ({jitter})"
            )
        if self.per_rank < 1:
            raise ConfigError(
                f"CorridorScenario: width {self.width} m leaves no room for a robot with "
                f"wall_clearance {self.wall_clearance} m"
            )
        ranks = math.ceil(math.ceil(self.num_robots / 2) / self.per_rank)
        # The jitter is below wall_clearance - body_radius (checked above): a jittered
        # robot still starts between the walls' ends.
        depth = self.row_offset + (ranks - 1) * self.spacing
        if depth + self.wall_clearance > 0.5 * self.length:
            raise ConfigError(
                f"CorridorScenario: {self.num_robots} robots need {ranks} ranks reaching "
                f"|x| = {depth:.2f} m, beyond the walls (length/2 - wall_clearance = "
                f"{0.5 * self.length - self.wall_clearance:.2f} m). Use longer walls, a wider "
                "corridor or fewer robots."
            )

    @property
    def per_rank(self) -> int:
        usable = self.width - 2.0 * self.wall_clearance
        return math.floor(usable / self.spacing + 1e-9) + 1 if usable >= 0 else 0

    @property
    def num_slots(self) -> int:
        return self.slots or self.num_robots

    @property
    def num_segments(self) -> int:
        return 2

    @property
    def num_discs(self) -> int:
        return 0

    def start_slots(self, count: Array | int) -> tuple[Array, Array]:
        """``(N, 2)`` start slots of ``count`` robots (slot ``i`` for robot ``i``; rows past
        ``count`` are unused) and ``(N,)`` bool, True for the right group."""
        i = jnp.arange(self.num_robots)
        left = (count + 1) // 2
        right = i >= left
        index = jnp.where(right, i - left, i)
        group = jnp.where(right, count - left, left)
        rank, slot = index // self.per_rank, index % self.per_rank
        in_rank = jnp.minimum(self.per_rank, group - rank * self.per_rank)
        y = (slot - 0.5 * (in_rank - 1)) * self.spacing
        x = jnp.where(right, 1.0, -1.0) * (self.row_offset + rank * self.spacing)
        return jnp.stack([x, y], -1).astype(jnp.float32), right

    def __call__(self, key: Array) -> Layout:
        k_count, k_order, k_jit, k_width = jax.random.split(key, 4)
        n = self.num_robots
        count = (
            n
            if self.min_robots is None
            else jax.random.randint(k_count, (), self.min_robots, n + 1)
        )
        start, right = self.start_slots(count)
        if self.shuffle_goals:
            # Sorting by group (left, right, unused), ties broken at random, lists each
            # group's slots in a random order where the group's own rows are.
            group = jnp.where(jnp.arange(n) >= count, 2, right.astype(jnp.int32))
            order = jnp.argsort(group + 0.5 * jax.random.uniform(k_order, (n,)))
            goal = start[order] * jnp.array([-1.0, 1.0])
        else:
            goal = start * jnp.array([-1.0, 1.0])
        if self.position_jitter > 0:
            noise = jax.random.uniform(
                k_jit, (2, n, 2), minval=-self.position_jitter, maxval=self.position_jitter
            )
            start, goal = start + noise[0], goal + noise[1]
        heading = jnp.where(right, jnp.pi, 0.0)
        half_l = 0.5 * self.length
        half_w = 0.5 * self.width
        if self.width_jitter > 0:
            half_w = half_w + 0.5 * jax.random.uniform(k_width, (), maxval=self.width_jitter)
        walls = jnp.array([[[-1.0, 1.0], [1.0, 1.0]], [[-1.0, -1.0], [1.0, -1.0]]]) * jnp.stack(
            [half_l, half_w]
        )
        layout = make_layout(start, goal, heading, self.body_radius, self.num_slots, segment=walls)
        return layout if self.min_robots is None else _keep_robots(layout, count)


@dataclasses.dataclass(frozen=True, eq=False)
class LayoutScenario:
    """A user-supplied fixed layout (the same every reset, except random headings when
    ``heading`` is None).

    Args:
      start: ``(N, 2)`` start positions (m).
      goal: ``(N, 2)`` goal positions (m).
      radius: body radius, scalar or ``(N,)`` (m).
      heading: ``(N,)`` initial headings (rad), or None for uniform random headings.
      segments: ``(S, 2, 2)`` line obstacles (m), optional.
      discs: ``(M, 3)`` static discs ``[x, y, radius]`` (m), optional.
      slots: robot slots (>= N).
    """

    start: np.ndarray
    goal: np.ndarray
    radius: float | np.ndarray = 0.2
    heading: np.ndarray | None = None
    segments: np.ndarray | None = None
    discs: np.ndarray | None = None
    slots: int | None = None

    def __post_init__(self) -> None:
        owner = "LayoutScenario"
        start, goal, radius = _layout_robots(owner, self.start, self.goal, self.radius)
        n = start.shape[0]
        _check_slots(owner, n, self.slots)
        heading = None
        if self.heading is not None:
            heading = np.asarray(self.heading, np.float32)
            if heading.shape != (n,):
                raise ConfigError(f"{owner}.heading must have shape ({n},), got {heading.shape}")
            check_finite_array(owner, "heading", heading, -MAX_EXTENT, MAX_EXTENT)
        segments, discs = _layout_obstacles(owner, self.segments, self.discs)
        _check_clear_of_obstacles(owner, start, radius, segments, discs)
        for name, value in (
            ("start", start),
            ("goal", goal),
            ("radius", radius),
            ("heading", heading),
            ("segments", segments),
            ("discs", discs),
        ):
            object.__setattr__(self, name, value)

    @property
    def num_robots(self) -> int:
        return self.start.shape[0]

    @property
    def num_slots(self) -> int:
        return self.slots or self.num_robots

    @property
    def num_segments(self) -> int:
        return self.segments.shape[0]

    @property
    def num_discs(self) -> int:
        return self.discs.shape[0]

    def __call__(self, key: Array) -> Layout:
        heading = _random_headings(key, self.num_robots) if self.heading is None else self.heading
        return make_layout(
            self.start,
            self.goal,
            heading,
            self.radius,
            self.num_slots,
            segment=self.segments,
            disc_position=self.discs[:, :2],
            disc_radius=self.discs[:, 2],
        )


def _layout_robots(
    owner: str, start: Any, goal: Any, radius: Any
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validated ``(N, 2)`` starts and goals and ``(N,)`` radii of a fixed layout."""
    start = np.asarray(start, np.float32)
    goal = np.asarray(goal, np.float32)
    if start.ndim != 2 or start.shape[1] != 2 or start.shape[0] < 1:
        raise ConfigError(f"{owner}.start must have shape (N, 2), got {start.shape}")
    if goal.shape != start.shape:
        raise ConfigError(f"{owner}.goal must have shape {start.shape}, got {goal.shape}")
    n = start.shape[0]
    radius = np.broadcast_to(np.asarray(radius, np.float32), (n,)).copy()
    if np.any(radius <= 0) or not np.all(np.isfinite(radius)):
        raise ConfigError(f"{owner}.radius must be positive and finite, got {radius}")
    check_finite_array(owner, "radius", radius, 0.0, MAX_BODY_RADIUS)
    for name, arr in (("start", start), ("goal", goal)):
        if not np.all(np.isfinite(arr)):
            raise ConfigError(f"{owner}.{name} must be finite")
        check_finite_array(owner, name, arr, -MAX_EXTENT, MAX_EXTENT)
    gaps = np.linalg.norm(start[:, None] - start[None], axis=-1) + np.eye(n) * 1e9
    touching = gaps <= radius[:, None] + radius[None, :]
    if np.any(touching):
        i, j = np.argwhere(touching)[0]
        raise ConfigError(f"{owner}: robots {i} and {j} overlap at their starts")
    return start, goal, radius


def _layout_obstacles(owner: str, segments: Any, discs: Any) -> tuple[np.ndarray, np.ndarray]:
    """Validated ``(S, 2, 2)`` segments and ``(M, 3)`` discs of a fixed layout (None: none)."""
    segment_array = np.zeros((0, 2, 2), np.float32)
    if segments is not None:
        segment_array = np.asarray(segments, np.float32).reshape(-1, 2, 2)
        check_finite_array(owner, "segments", segment_array, -MAX_EXTENT, MAX_EXTENT)
    disc_array = np.zeros((0, 3), np.float32)
    if discs is not None:
        disc_array = np.asarray(discs, np.float32).reshape(-1, 3)
        check_finite_array(owner, "discs", disc_array, -MAX_EXTENT, MAX_EXTENT)
        if np.any(disc_array[:, 2] <= 0):
            raise ConfigError(f"{owner}.discs radii (third column) must be positive")
    return segment_array, disc_array


def _check_clear_of_obstacles(
    owner: str, start: np.ndarray, radius: np.ndarray, segments: np.ndarray, discs: np.ndarray
) -> None:
    """Raise ConfigError if a start position touches a segment or a static disc."""
    for k, (a, b) in enumerate(segments):
        d = b - a
        s = np.clip(((start - a) @ d) / max(float(d @ d), 1e-12), 0.0, 1.0)
        gap = np.linalg.norm(start - (a + s[:, None] * d), axis=-1)
        if np.any(gap <= radius):
            i = int(np.argmax(gap <= radius))
            raise ConfigError(f"{owner}: robot {i} starts touching segment {k}")
    for k, (x, y, r) in enumerate(discs):
        gap = np.linalg.norm(start - np.array([x, y]), axis=-1)
        if np.any(gap <= radius + r):
            i = int(np.argmax(gap <= radius + r))
            raise ConfigError(f"{owner}: robot {i} starts touching disc {k}")


@dataclasses.dataclass(frozen=True)
class MixtureScenario:
    """Draw each episode from one of several scenarios with fixed probabilities.

    All members must have the same ``num_slots``; obstacles are padded to the largest
    member. Every member is generated and one is selected, so the cost is their sum.
    """

    scenarios: tuple[Scenario, ...]
    probabilities: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        if len(self.scenarios) == 0:
            raise ConfigError("MixtureScenario.scenarios must not be empty")
        slots = {s.num_slots for s in self.scenarios}
        if len(slots) != 1:
            raise ConfigError(
                f"MixtureScenario: all scenarios need the same num_slots, got {sorted(slots)}"
            )
        if self.probabilities is not None:
            p = np.asarray(self.probabilities, np.float64)
            bad = p.shape != (len(self.scenarios),) or not np.all(np.isfinite(p))
            if bad or np.any(p < 0) or p.sum() <= 0:
                raise ConfigError(
                    "MixtureScenario.probabilities must be finite, non-negative, one per scenario, "
                    f"with a positive sum; got {self.probabilities}"
                )

    @property
    def num_slots(self) -> int:
        return self.scenarios[0].num_slots

    @property
    def num_segments(self) -> int:
        return max(s.num_segments for s in self.scenarios)

    @property
    def num_discs(self) -> int:
        return max(s.num_discs for s in self.scenarios)

    def __call__(self, key: Array) -> Layout:
        k_pick, k_gen = jax.random.split(key)
        keys = jax.random.split(k_gen, len(self.scenarios))
        layouts = [
            s(k).padded(self.num_slots, self.num_segments, self.num_discs)
            for s, k in zip(self.scenarios, keys, strict=True)
        ]
        p = None if self.probabilities is None else jnp.asarray(self.probabilities)
        index = jax.random.choice(k_pick, len(layouts), p=None if p is None else p / p.sum())
        return jax.tree.map(lambda *xs: jnp.stack(xs)[index], *layouts)


# The eight symmetries of a square centred on the origin (4 rotations, each with and
# without a mirror), as 2x2 matrices of 0 and +-1: applying one is exact in floats.
_SQUARE_SYMMETRIES = np.array(
    [
        [[1, 0], [0, 1]],
        [[0, -1], [1, 0]],
        [[-1, 0], [0, -1]],
        [[0, 1], [-1, 0]],
        [[1, 0], [0, -1]],
        [[0, 1], [1, 0]],
        [[-1, 0], [0, 1]],
        [[0, -1], [-1, 0]],
    ],
    np.float32,
)
# Bases whose layout distribution is invariant under those symmetries and whose headings
# are i.i.d. uniform, independent of the positions: the pool may re-randomise them.
_AUGMENTABLE = (RandomScenario,)
MAX_POOL_SIZE = 1 << 16
# Layouts drawn per vmapped chunk while filling a pool (bounds the sampler's memory).
_POOL_CHUNK = 1024
_POOL_COMPILER_OPTIONS = {"xla_backend_optimization_level": 0}


@dataclasses.dataclass(frozen=True)
class PooledScenario:
    """A pool of ``size`` layouts pre-drawn once from ``base``; each reset picks one.

    For training auto-reset: ``NavigationEnv.step`` computes a reset layout at every step
    (and selects it where an episode ended), so a slow sampler such as
    :class:`RandomScenario`'s sequential rejection loop costs every step. A pooled draw is
    one gather. The pool is drawn from ``jax.random.split(key(seed), size)`` on first
    use and cached per ``(base, size, seed)`` in this process (not a field: the scenario
    stays a small hashable value whose repr names only base, size, seed and augment).

    With ``augment`` (only for bases invariant under it, i.e. :class:`RandomScenario`)
    each draw also applies a uniformly chosen symmetry of the square (rotation by a
    multiple of 90 degrees, optionally mirrored; exact in floats, so every spacing and
    bound of the base still holds) and redraws the active robots' headings uniformly,
    which is exactly the base's distribution given the pooled positions: ``8 * size``
    position sets instead of a fresh one per episode. Evaluation should keep the exact
    base (the protocol's episode seeds).

    Attributes:
      base: the scenario to draw from (any :class:`Scenario`).
      size: pooled layouts, in ``[1, MAX_POOL_SIZE]``.
      seed: PRNG seed of the pool.
      augment: random square symmetry and fresh headings at each draw.
    """

    base: Scenario
    size: int = 4096
    seed: int = 0
    augment: bool = True

    def __post_init__(self) -> None:
        owner = "PooledScenario"
        needed = ("num_slots", "num_segments", "num_discs")
        if not callable(self.base) or not all(hasattr(self.base, n) for n in needed):
            raise ConfigError(
                f"{owner}.base must be a scenario (callable, with {', '.join(needed)}), "
                f"got {type(self.base).__name__}"
            )
        for name, high in (("size", MAX_POOL_SIZE), ("seed", 2**32 - 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise ConfigError(f"{owner}.{name} must be an integer, got {value!r}")
            check_range(owner, name, value, 1 if name == "size" else 0, high, integer=True)
        if not isinstance(self.augment, (bool, np.bool_)):
            raise ConfigError(f"{owner}.augment must be True or False, got {self.augment!r}")
        if self.augment and not isinstance(self.base, _AUGMENTABLE):
            raise ConfigError(
                f"{owner}.augment: rotating/mirroring the square and redrawing headings "
                "keeps the layout distribution only of a "
                f"{' or '.join(c.__name__ for c in _AUGMENTABLE)} base, not "
                f"{type(self.base).__name__}; use augment=False"
            )

    @property
    def num_slots(self) -> int:
        return self.base.num_slots

    @property
    def num_segments(self) -> int:
        return self.base.num_segments

    @property
    def num_discs(self) -> int:
        return self.base.num_discs

    @property
    def body_radius(self) -> float | None:
        """The base's robot body radius (m), None for a base without one: the pool
        holds the base's robots."""
        return getattr(self.base, "body_radius", None)

    def layouts(self) -> tuple[Layout, Layout]:
        """``(pool, varying)``: the pooled layouts as NumPy arrays and, per field, a
        Python bool saying whether that field has the leading ``(size,)`` axis (fields
        equal in every layout, such as radius or active, are stored once)."""
        return _draw_pool(self.base, int(self.size), int(self.seed), bool(self.augment))

    def __call__(self, key: Array) -> Layout:
        k_pick, k_sym, k_head = jax.random.split(key, 3)
        pool, varying = self.layouts()
        index = jax.random.randint(k_pick, (), 0, self.size)
        layout = jax.tree.map(
            lambda x, v: jnp.asarray(x)[index] if v else jnp.asarray(x), pool, varying
        )
        if not self.augment:
            return layout
        m = jnp.asarray(_SQUARE_SYMMETRIES)[jax.random.randint(k_sym, (), 0, 8)]
        # x * (a, c) + y * (b, d): one term is +-0, so the sum is exact (no rounding).
        turn = lambda p: p[..., :1] * m[:, 0] + p[..., 1:] * m[:, 1]
        active = layout.active[:, None]
        heading = _random_headings(k_head, layout.num_slots)
        # Parked slots keep their positions and headings: only active robots move.
        return layout.replace(
            start=jnp.where(active, turn(layout.start), layout.start),
            goal=jnp.where(active, turn(layout.goal), layout.goal),
            heading=jnp.where(layout.active, heading, layout.heading),
            segment=turn(layout.segment),
            disc_position=turn(layout.disc_position),
        )


@functools.lru_cache(maxsize=8)
def _draw_pool(base: Scenario, size: int, seed: int, augment: bool) -> tuple[Layout, Layout]:
    """``size`` layouts of ``base`` as NumPy arrays, constant fields folded (see
    :meth:`PooledScenario.layouts`)."""
    pool = _drawn_layouts(base, size, seed)
    if augment:
        # Active headings are redrawn at every draw; zeroing them lets the field fold.
        pool = pool.replace(heading=np.where(pool.active, 0.0, pool.heading).astype(np.float32))
    varying = jax.tree.map(lambda x: bool(np.any(x != x[:1])), pool)
    pool = jax.tree.map(lambda x, v: x if v else x[0], pool, varying)
    return pool, varying


@functools.lru_cache(maxsize=8)
def _drawn_layouts(base: Scenario, size: int, seed: int) -> Layout:
    """``base`` at the keys ``jax.random.split(key(seed), size)``, as ``(size, ...)``
    NumPy arrays; drawn once per process and argument triple."""
    chunk = min(size, _POOL_CHUNK)
    chunks = -(-size // chunk)

    def draw(first: Array) -> Layout:
        keys = jax.random.split(jax.random.key(seed), chunks * chunk)
        return jax.vmap(base)(jax.lax.dynamic_slice_in_dim(keys, first, chunk))

    # An ahead-of-time compiled program runs at once even when the pool is first asked
    # for inside a jit or vmap trace, so the pool becomes a constant of the traced
    # program, not a computation in it. Without LLVM's optimisation passes this one-off
    # program compiles several times faster, which outweighs its slower run.
    compiled = jax.jit(draw).lower(0).compile(_POOL_COMPILER_OPTIONS)
    parts = [jax.tree.map(np.asarray, compiled(i * chunk)) for i in range(chunks)]
    return jax.tree.map(lambda *xs: np.concatenate(xs)[:size], *parts)


# The obstacle scene: the random scenario with static discs among its points.
OBSTACLE_DISCS = 8
# The corridor with the randomness a protocol needs (the evaluation's and the training
# stages' corridor): every start and goal jittered by up to 0.15 m per axis, each robot
# given a random goal slot of its group.
RANDOMISED_CORRIDOR = {"position_jitter": 0.15, "shuffle_goals": True}
SCENARIOS = {
    "circle": CircleScenario,
    "random": RandomScenario,
    "corridor": CorridorScenario,
    "obstacles": functools.partial(RandomScenario, discs=OBSTACLE_DISCS),
}


def make_scenario(name: str, num_robots: int, **kwargs) -> Scenario:
    """Build a named scenario (``circle``, ``random``, ``corridor`` or ``obstacles``: the
    random scenario with :data:`OBSTACLE_DISCS` static discs) with ``num_robots``."""
    if name not in SCENARIOS:
        raise ConfigError(f"unknown scenario {name!r}; choose one of {sorted(SCENARIOS)}")
    return SCENARIOS[name](num_robots=num_robots, **kwargs)


def protocol_scenario(name: str, num_robots: int, conditions: str = "physical") -> Scenario:
    """The evaluation protocol's scenario ``name`` (docs/method.md section 7): the
    randomised corridor, and under the ``authors`` conditions the authors' 9 m random
    square (:data:`AUTHORS_RANDOM_SIZE`) for the random and obstacle scenes. The
    evaluation and the trainer's validation build their episodes with it."""
    options: dict[str, Any] = dict(RANDOMISED_CORRIDOR) if name == "corridor" else {}
    if conditions == "authors" and name in ("random", "obstacles"):
        options["size"] = AUTHORS_RANDOM_SIZE
    return make_scenario(name, num_robots, **options)


def scenario_names() -> Sequence[str]:
    return tuple(SCENARIOS)
