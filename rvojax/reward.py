"""The RVO-area and expected-collision-time shaped reward (paper eq. 5; docs/method.md
section 4)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from rvojax import geometry as geo
from rvojax.validation import check_range

Array = jax.Array

# Largest magnitude of a reward constant (per step; the paper's are below 4).
REWARD_BOUND = 1000.0


@struct.dataclass
class RewardParams:
    """Constants of paper eq. 5 (letters in brackets) and rvojax's optional extras.

    Every field is a pytree leaf, so many reward settings can be vmapped in one compile.

    Attributes:
      free_base: [a] reward when the command is outside every RVO.
      velocity_weight: [b] weight of ``|v_cmd - v_des|`` (s/m) outside the RVOs.
      risk_base: [c] base reward inside an RVO with ``xi > danger_time``.
      risk_weight: [d] weight of ``1 / (xi + f)`` inside an RVO (s).
      danger_weight: [e] weight of ``1 / (xi + f)`` when ``xi <= danger_time`` (s).
      time_offset: [f] the offset in ``1 / (xi + f)`` (s).
      danger_time: the 0.1 s threshold on ``xi`` (s).
      danger_base: added in the ``xi <= danger_time`` case; the paper has 0, the authors'
        code adds ``c`` there (0.3).
      collision_penalty: added at the step a robot collides (authors' code: 0).
      arrival_bonus: added at the step a robot arrives (authors' code: 0, never fired).
    """

    free_base: float = 0.3
    velocity_weight: float = 1.0
    risk_base: float = 0.3
    risk_weight: float = 1.2
    danger_weight: float = 3.6
    time_offset: float = 0.2
    danger_time: float = 0.1
    danger_base: float = 0.0
    collision_penalty: float = 0.0
    arrival_bonus: float = 0.0

    def __post_init__(self) -> None:
        o = "RewardParams"
        # Finite and bounded: a NaN or huge constant would pass into every reward and
        # make the first update diverge. Bases may be negative, the weights may not (they
        # scale penalties); a collision penalty is <= 0 and an arrival bonus >= 0.
        for name in ("free_base", "risk_base", "danger_base"):
            check_range(o, name, getattr(self, name), -REWARD_BOUND, REWARD_BOUND)
        for name in ("velocity_weight", "risk_weight", "danger_weight"):
            check_range(o, name, getattr(self, name), 0.0, REWARD_BOUND)
        check_range(o, "time_offset", self.time_offset, 0.0, 10.0, low_open=True)
        check_range(o, "danger_time", self.danger_time, 0.0, 10.0)
        check_range(o, "collision_penalty", self.collision_penalty, -REWARD_BOUND, 0.0)
        check_range(o, "arrival_bonus", self.arrival_bonus, 0.0, REWARD_BOUND)


def rvo_reward(
    command: Array,
    desired: Array,
    min_collision_time: Array,
    arrived: Array,
    collided: Array,
    params: RewardParams,
    valid_command: Array | None = None,
) -> Array:
    """Per-robot RVO reward.

    Args:
      command: ``(..., 2)`` commanded velocity ``v_cmd`` (m/s).
      desired: ``(..., 2)`` desired velocity ``v_des`` before the step (m/s).
      min_collision_time: ``(...)`` ``xi``, the smallest expected collision time of the
        command over all in-range neighbours whose cone contains it (``inf`` if none) (s).
      arrived, collided: ``(...)`` bool, events of this step (for the optional extras).
      params: :class:`RewardParams`.
      valid_command: ``(...)`` bool or None (all valid). False marks a command that
        stands in for a non-finite action (the environment then commands zero velocity):
        the constants ``a``, ``c``, ``danger_base`` and ``arrival_bonus`` count as
        ``min(constant, 0)`` there, so such a step earns no bonus and its reward is at
        most 0 (the weights are non-negative and ``collision_penalty <= 0``).

    Returns:
      ``(...)`` reward:
      ``a - b |v_cmd - v_des|`` outside the RVOs, ``c - d / (xi + f)`` inside with
      ``xi > 0.1``, and ``danger_base - e / (xi + f)`` when ``xi <= 0.1``.
    """

    def bonus(value: float | Array) -> float | Array:
        if valid_command is None:
            return value
        return jnp.where(valid_command, value, jnp.minimum(value, 0.0))

    in_rvo = jnp.isfinite(min_collision_time)
    xi = jnp.where(in_rvo, min_collision_time, 0.0)
    inverse = 1.0 / (xi + params.time_offset)
    free = bonus(params.free_base) - params.velocity_weight * geo.norm(command - desired)
    risky = bonus(params.risk_base) - params.risk_weight * inverse
    danger = bonus(params.danger_base) - params.danger_weight * inverse
    reward = jnp.where(in_rvo, jnp.where(xi > params.danger_time, risky, danger), free)
    reward = reward + jnp.where(collided, params.collision_penalty, 0.0)
    return reward + jnp.where(arrived & ~collided, bonus(params.arrival_bonus), 0.0)
