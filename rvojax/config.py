"""Training configuration: frozen dataclasses, named presets, a curriculum of stages.

Everything the trainer uses is here, so one :class:`TrainConfig` (stored as JSON next to
every checkpoint) reproduces a run. Presets:

- ``default``: rvojax's fast setting, tuned to reach the paper's success rates on a
  2-core CPU (see BENCHMARKS.md for the measured curve and the reasons for each change);
- ``paper``: the authors' hyperparameters (docs/method.md section 6), for reference runs;
- ``scenes``: the shipped ``default`` policy fine-tuned on random, corridor and obstacle
  scenes mixed with the circle;
- ``refined``: the shipped ``scenes`` policy fine-tuned twice more the same way, in one
  run (the second stage restarts the learner);
- ``smoke``: a seconds-long run for tests and CI.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from rvojax.env import CONDITIONS, POLICY_FIELDS, EnvParams
from rvojax.networks import NetworkConfig
from rvojax.ppo import PPOConfig
from rvojax.reward import RewardParams
from rvojax.scenarios import (
    MAX_EXTENT,
    MAX_POOL_SIZE,
    OBSTACLE_DISCS,
    RANDOMISED_CORRIDOR,
    CircleScenario,
    CorridorScenario,
    MixtureScenario,
    PooledScenario,
    RandomScenario,
    Scenario,
)
from rvojax.validation import (
    ConfigError,
    check_choice,
    check_path_component,
    check_range,
    is_concrete_number,
)


@dataclasses.dataclass(frozen=True)
class StageConfig:
    """One curriculum stage.

    Attributes:
      num_robots: robots per training episode (the maximum, with ``min_robots``).
      min_robots: if set, each episode's robot count is drawn from
        ``[min_robots, num_robots]`` (circle episodes).
      iterations: PPO iterations in this stage.
      circle_radius: radius of the training circle (m).
      random_rotation: rotate the ring randomly at each reset (the authors never
        re-randomise start positions).
      position_jitter: uniform start/goal noise per axis (m).
      random_fraction: probability that an episode is drawn from the random scenario
        instead of the circle (0: circle only, as in the paper).
      random_size: side of the random scenario's square (m), also the obstacle scene's.
      corridor_fraction: probability of a corridor episode (two walls, the protocol's
        randomised corridor; with ``min_robots``, a random robot count too).
      obstacle_fraction: probability of an obstacle episode (the random scenario with
        :data:`~rvojax.scenarios.OBSTACLE_DISCS` static discs). The circle gets what the
        three fractions leave; they must sum to at most 1.
      num_envs: environments in this stage (None: ``PPOConfig.num_envs``); e.g. more
        environments, hence larger and less noisy batches, once the crowd is large.
      lr_scale: multiplies every learning rate during this stage (fine-tuning).
      env: simulator parameters of this stage (None: ``TrainConfig.env``), e.g. the
        evaluation's virtual radius, so the policy meets the states inside its safety
        margin that it meets when evaluated.
        Its ``action_scale`` must equal ``TrainConfig.env``'s (the policy's ``mu``).
      layout_pool: if positive, random episodes draw from a
        :class:`~rvojax.scenarios.PooledScenario` of this many layouts pre-drawn from
        the random scenario (seed 0; a random square symmetry and fresh headings per
        episode) instead of running its rejection sampler at every step: the
        auto-reset then costs a gather (BENCHMARKS.md section 1); likewise for the
        obstacle scene. 0: the exact samplers.
      authors_envs: this many of the stage's environments (the last ones) simulate
        under the authors'-simulator rules with the test scripts' action scale
        (:meth:`~rvojax.env.EnvParams.under_authors_rules`: one-sided turn clip,
        rounding, ..., ``mu = 1.0``), the stage's margins and rewards unchanged, so the
        policy also learns the dynamics the paper's numbers were measured in. It is
        still evaluated and shipped with its own ``mu``. 0: all physical.
      random_parked: random episodes start with up to this many robots already parked on
        their goals (``RandomScenario.parked``; at most ``num_robots - 1``): more of the
        late, crowded states a random test episode ends in. 0: none.
      restart_schedule: if positive, the stage starts a fresh learner from the moving
        average of the parameters the stage before ended with: new optimiser states and
        a learning-rate schedule of its own, annealed over this many iterations from the
        stage's full rate (``ppo.anneal_lr``; ``ppo.total_iterations`` is the schedule
        of the other stages). Running a fine-tune again from its result is such a
        stage, in the same run. 0: the run's schedule and optimiser states go on. Not on
        the first stage, which always starts a fresh learner.
    """

    num_robots: int = 10
    iterations: int = 100
    min_robots: int | None = None
    circle_radius: float = 4.0
    random_rotation: bool = True
    position_jitter: float = 0.0
    random_fraction: float = 0.0
    random_size: float = 10.0
    corridor_fraction: float = 0.0
    obstacle_fraction: float = 0.0
    num_envs: int | None = None
    lr_scale: float = 1.0
    env: EnvParams | None = None
    layout_pool: int = 0
    authors_envs: int = 0
    random_parked: int = 0
    restart_schedule: int = 0

    def __post_init__(self) -> None:
        o = "StageConfig"
        check_range(o, "num_robots", self.num_robots, 1, 256, integer=True)
        if self.min_robots is not None:
            check_range(o, "min_robots", self.min_robots, 1, self.num_robots, integer=True)
        if self.num_envs is not None:
            check_range(o, "num_envs", self.num_envs, 1, 10**6, integer=True)
        check_range(o, "lr_scale", self.lr_scale, 0.0, 100.0, low_open=True)
        check_range(o, "iterations", self.iterations, 0, 10**7, integer=True)
        check_range(o, "random_fraction", self.random_fraction, 0.0, 1.0)
        check_range(o, "corridor_fraction", self.corridor_fraction, 0.0, 1.0)
        check_range(o, "obstacle_fraction", self.obstacle_fraction, 0.0, 1.0)
        others = self._scene_fraction
        if others > 1.0 + 1e-9:
            raise ConfigError(
                f"{o}: random_fraction + corridor_fraction + obstacle_fraction = {others:g} "
                "must be at most 1 (the circle gets the rest)"
            )
        # Checked here as well as by the scenarios, which see only some of them (no
        # random scenario without random_fraction) and would name their own fields.
        check_range(o, "circle_radius", self.circle_radius, 0.0, MAX_EXTENT, low_open=True)
        check_range(o, "position_jitter", self.position_jitter, 0.0, MAX_EXTENT)
        check_range(o, "random_size", self.random_size, 0.0, MAX_EXTENT, low_open=True)
        check_range(o, "layout_pool", self.layout_pool, 0, MAX_POOL_SIZE, integer=True)
        check_range(o, "authors_envs", self.authors_envs, 0, 10**6, integer=True)
        check_range(o, "random_parked", self.random_parked, 0, self.num_robots - 1, integer=True)
        check_range(o, "restart_schedule", self.restart_schedule, 0, 10**7, integer=True)
        if self.env is not None and not isinstance(self.env, EnvParams):
            raise ConfigError(f"{o}.env must be EnvParams or None, got {type(self.env).__name__}")
        # Building the scenario validates its geometry at construction time.
        self.scenario()

    def ppo(self, base: PPOConfig) -> PPOConfig:
        """The PPO settings of this stage: ``base`` with this stage's overrides."""
        return dataclasses.replace(
            base,
            num_envs=self.num_envs or base.num_envs,
            total_iterations=self.restart_schedule or base.total_iterations,
            actor_lr=base.actor_lr * self.lr_scale,
            critic_lr=base.critic_lr * self.lr_scale,
            encoder_lr=base.encoder_lr * self.lr_scale,
        )

    def env_params(self, base: EnvParams) -> EnvParams:
        """The simulator parameters of this stage: its own, else ``base``."""
        return base if self.env is None else self.env

    @property
    def _scene_fraction(self) -> float:
        """The probability of an episode from another scene than the circle."""
        return self.random_fraction + self.corridor_fraction + self.obstacle_fraction

    def shares(self) -> tuple[tuple[str, float], ...]:
        """``(scene, probability)`` of every scene with a positive share, the circle
        first (it gets what the other fractions leave)."""
        shares = (
            ("circle", max(1.0 - self._scene_fraction, 0.0)),
            ("random", self.random_fraction),
            ("corridor", self.corridor_fraction),
            ("obstacles", self.obstacle_fraction),
        )
        return tuple((name, p) for name, p in shares if p > 0.0)

    def scenario(self) -> Scenario:
        """The stage's episode generator: the circle, or a mixture with the random,
        corridor and obstacle scenes by their fractions."""
        random = RandomScenario(self.num_robots, self.random_size)
        scenes = {
            "circle": self._circle,
            "random": lambda: self._pooled(dataclasses.replace(random, parked=self.random_parked)),
            "corridor": lambda: CorridorScenario(
                self.num_robots, min_robots=self.min_robots, **RANDOMISED_CORRIDOR
            ),
            "obstacles": lambda: self._pooled(dataclasses.replace(random, discs=OBSTACLE_DISCS)),
        }
        shares = self.shares()
        if len(shares) == 1:
            return scenes[shares[0][0]]()
        return MixtureScenario(
            tuple(scenes[name]() for name, _ in shares), tuple(p for _, p in shares)
        )

    def describe(self) -> str:
        """``circle x10``, or the robot range and scene mixture, e.g. ``x10-20: circle
        0.7, random 0.3``, a random square other than 10 m, the environments under the
        authors' rules and a restart of the schedule if any."""
        robots = f"x{self.num_robots}"
        if self.min_robots is not None:
            robots = f"x{self.min_robots}-{self.num_robots}"
        shares = self.shares()
        if shares == (("circle", 1.0),):
            text = f"circle {robots}"
        else:
            text = f"{robots}: " + ", ".join(f"{name} {p:g}" for name, p in shares)
        if (self.random_fraction or self.obstacle_fraction) and (
            self.random_size != StageConfig.random_size
        ):
            text += f"; a {self.random_size:g} m random square"
        if self.random_parked and self.random_fraction:
            text += f"; up to {self.random_parked} random robots parked at the start"
        if self.authors_envs:
            text += f"; {self.authors_envs} envs under the authors' rules"
        if self.restart_schedule:
            text += f"; a fresh learner on a {self.restart_schedule}-iteration schedule"
        return text

    def _circle(self) -> CircleScenario:
        return CircleScenario(
            num_robots=self.num_robots,
            radius=self.circle_radius,
            random_rotation=self.random_rotation,
            position_jitter=self.position_jitter,
            min_robots=self.min_robots,
        )

    def _pooled(self, scenario: RandomScenario) -> Scenario:
        return PooledScenario(scenario, size=self.layout_pool) if self.layout_pool > 0 else scenario


# The scenarios a validation can run (several of them comma-separated).
VALIDATION_SCENARIOS = ("circle", "random")
VALIDATION_CONDITIONS = CONDITIONS
KEPT_POLICIES = ("best", "final")


@dataclasses.dataclass(frozen=True)
class ValidationConfig:
    """Periodic evaluation during training, on seeds disjoint from ``eval.py``'s.

    Attributes:
      every: evaluate every this many iterations (0: only at the end of each stage).
      episodes: episodes per setting.
      robots: robot numbers evaluated (paper protocol).
      scenario: ``circle``, ``random`` or ``circle,random``: with both, every robot
        number is validated in each scenario and the score is the mean over all the
        settings (results keyed ``"circle 10"``, ``"random 10"``, ... instead of
        ``"10"``), so a fine-tune on mixed scenes keeps no checkpoint that lost one.
      conditions: ``physical`` (rvojax's simulator), ``authors`` (the rules of the
        simulator the paper was measured in, :meth:`EnvParams.authors`, and its 9 m
        random square, as ``eval.py --conditions authors``) or ``physical,authors``:
        with both, every setting is validated under each (results keyed ``"authors
        10"``, ``"authors random 10"``, ...) and the score is the mean over all of them,
        so the kept policy is one that holds under both rules.
      seed: base seed of the validation episodes.
      keep: the policy the run hands over: ``best``, the best-validated moving average
        (kept in ``best/``), or ``final``, the moving average at the end (``final/``;
        validation then only monitors the run and no ``best/`` is written). In a
        fine-tune whose rate anneals to zero the final policy held out as well as or
        better than the pick of a 100-episode validation, whose maximum over a run's
        validations is mostly the validation's own noise (docs/experiments.md).
    """

    every: int = 20
    episodes: int = 50
    robots: tuple[int, ...] = (10, 20)
    scenario: str = "circle"
    conditions: str = "physical"
    seed: int = 10_007
    keep: str = "best"

    @property
    def keeps_best(self) -> bool:
        """Whether the run writes and hands over ``best/`` (else ``final/`` alone)."""
        return self.keep == "best"

    @property
    def scenarios(self) -> tuple[str, ...]:
        """The validated scenarios, in the order given."""
        return tuple(self.scenario.split(","))

    @property
    def condition_names(self) -> tuple[str, ...]:
        """The validation's simulator rules, in the order given."""
        return tuple(self.conditions.split(","))

    def __post_init__(self) -> None:
        check_range("ValidationConfig", "every", self.every, 0, 10**7, integer=True)
        check_range("ValidationConfig", "episodes", self.episodes, 1, 10**6, integer=True)
        for field, choices in (
            ("scenario", VALIDATION_SCENARIOS),
            ("conditions", VALIDATION_CONDITIONS),
        ):
            value = getattr(self, field)
            if not isinstance(value, str):
                raise ConfigError(
                    f"ValidationConfig.{field} = {value!r} must be a string: one of "
                    f"{choices}, or several of them comma-separated"
                )
            names = tuple(dict.fromkeys(part.strip() for part in value.split(",")))
            for name in names:
                check_choice("ValidationConfig", field, name, choices)
            object.__setattr__(self, field, ",".join(names))
        check_range("ValidationConfig", "seed", self.seed, 0, 2**32 - 1, integer=True)
        check_choice("ValidationConfig", "keep", self.keep, KEPT_POLICIES)
        if not all(is_concrete_number(r) for r in self.robots):
            raise ConfigError(f"ValidationConfig.robots must be robot numbers, got {self.robots!r}")
        for r in self.robots:
            check_range("ValidationConfig", "robots", r, 1, 256, integer=True)
        object.__setattr__(self, "robots", tuple(int(r) for r in self.robots))
        if not self.robots:
            raise ConfigError("ValidationConfig.robots must not be empty")


@dataclasses.dataclass(frozen=True)
class SelectionConfig:
    """Candidate selection: train several learners through the first curriculum stages
    and continue only the one that validates best.

    Candidate ``c`` is exactly the run of seed ``TrainConfig.seed + c`` up to the end of
    stage ``stages`` (its parameters, optimiser states and environments are drawn from
    that seed), so a selected candidate continues as that seed's own run would.

    Attributes:
      candidates: learners trained through the first ``stages`` stages (1: no selection,
        the plain curriculum).
      stages: how many leading curriculum stages the candidates run before the
        validation at their end picks one (the highest mean success, the first on a
        tie). Needs at least one stage after it.
      extra_iterations: the candidates also train this many leading iterations of the
        stage after those, and are validated and chosen there; the chosen one then goes
        on with that stage from its own environments, as its seed's run would. Ranks
        the candidates on the next stage's task (0: choose at the stage boundary).
    """

    candidates: int = 1
    stages: int = 1
    extra_iterations: int = 0

    def __post_init__(self) -> None:
        check_range("SelectionConfig", "candidates", self.candidates, 1, 64, integer=True)
        check_range("SelectionConfig", "stages", self.stages, 1, 10**3, integer=True)
        check_range(
            "SelectionConfig", "extra_iterations", self.extra_iterations, 0, 10**7, integer=True
        )


@dataclasses.dataclass(frozen=True)
class Leg:
    """One stretch of a run: iterations ``[start, stop)`` of curriculum stage ``stage``
    trained by candidate ``candidate`` (None: by the candidate the selection chose;
    ``stop`` None: to the end of the stage)."""

    candidate: int | None
    stage: int
    start: int = 0
    stop: int | None = None

    def end(self, stages: tuple[StageConfig, ...]) -> int:
        """The stage iteration this leg stops before."""
        return stages[self.stage].iterations if self.stop is None else self.stop


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """A whole training run.

    Attributes:
      name: preset or run name (recorded in checkpoints and the policy, and the run
        directory under ``runs/``): letters, digits, ``-``, ``_`` and ``.``, not ``.``
        or ``..``.
      seed: PRNG seed of the run (same seed, same run).
      env: simulator parameters used for training (:class:`~rvojax.env.EnvParams`).
      network: actor-critic architecture.
      ppo: PPO hyperparameters.
      stages: the curriculum, walked in order.
      validation: periodic evaluation (selects the best checkpoint).
      selection: candidate learners trained through the first stages, the best continued.
      kappa: neighbour slots in the observation.
      checkpoint_every: save the full training state every this many iterations.
      max_minutes: stop (with a final checkpoint) after this wall time; None: no limit.
      init_policy: fine-tuning: every learner starts from this policy's parameters (a
        shipped policy's name, a policy file or directory, or a run directory: its best
        policy) instead of a random initialisation, with fresh optimiser states; its
        network must be this config's. None: random initialisation.
    """

    name: str = "default"
    seed: int = 0
    env: EnvParams = EnvParams()
    network: NetworkConfig = NetworkConfig()
    ppo: PPOConfig = PPOConfig()
    stages: tuple[StageConfig, ...] = (StageConfig(4, 50), StageConfig(10, 200))
    validation: ValidationConfig = ValidationConfig()
    selection: SelectionConfig = SelectionConfig()
    kappa: int = 5
    checkpoint_every: int = 20
    max_minutes: float | None = None
    init_policy: str | None = None

    def __post_init__(self) -> None:
        # The name is the run directory under runs/: one safe path component.
        check_path_component("TrainConfig", "name", self.name)
        object.__setattr__(self, "stages", tuple(self.stages))
        if not self.stages:
            raise ConfigError("TrainConfig.stages must not be empty")
        # jax.random.key folds seeds modulo 2**32: larger ones would alias smaller ones.
        check_range("TrainConfig", "seed", self.seed, 0, 2**32 - 1, integer=True)
        check_range("TrainConfig", "kappa", self.kappa, 1, 64, integer=True)
        check_range(
            "TrainConfig", "checkpoint_every", self.checkpoint_every, 1, 10**7, integer=True
        )
        if self.max_minutes is not None:
            check_range("TrainConfig", "max_minutes", self.max_minutes, 0.0, 10.0**6, low_open=True)
        if self.init_policy is not None and (
            not isinstance(self.init_policy, str) or not self.init_policy.strip()
        ):
            raise ConfigError(
                f"TrainConfig.init_policy must be a policy name or path, or None; got "
                f"{self.init_policy!r}"
            )
        for index, stage in enumerate(self.stages):
            self._check_stage(index, stage)

        if self.selection.candidates > 1:
            if self.selection.stages >= len(self.stages):
                raise ConfigError(
                    f"TrainConfig.selection.stages must be in [1, {len(self.stages) - 1}] "
                    f"(at least one of the {len(self.stages)} stages must follow the "
                    f"selection), got {self.selection.stages}"
                )
            extra = self.selection.extra_iterations
            if extra == 0 and self.stages[self.selection.stages - 1].iterations == 0:
                raise ConfigError(
                    f"TrainConfig.stages[{self.selection.stages - 1}].iterations must be >= 1: "
                    "the selection validates the candidates at the end of that stage"
                )
            following = self.stages[self.selection.stages].iterations
            if extra >= following and extra > 0:
                raise ConfigError(
                    f"TrainConfig.selection.extra_iterations must be in [0, {following - 1}] "
                    f"(fewer than the {following} iterations of stage {self.selection.stages + 1}"
                    f", which the chosen candidate finishes), got {extra}"
                )
            last_seed = self.seed + self.selection.candidates - 1
            if last_seed > 2**32 - 1:
                raise ConfigError(
                    f"TrainConfig.seed + selection.candidates - 1 must be <= {2**32 - 1} "
                    f"(candidate c runs seed seed + c), got {last_seed}"
                )

    def _check_stage(self, index: int, stage: StageConfig) -> None:
        """The checks of a stage that need the run's other settings."""
        if index == 0 and stage.restart_schedule:
            raise ConfigError(
                f"TrainConfig.stages[0].restart_schedule must be 0 (the first stage always "
                f"starts a fresh learner on ppo.total_iterations), got {stage.restart_schedule}"
            )
        for name in POLICY_FIELDS if stage.env is not None else ():
            if getattr(stage.env, name) != getattr(self.env, name):
                raise ConfigError(
                    f"TrainConfig.stages[{index}].env.{name} must equal "
                    f"TrainConfig.env.{name} ({getattr(self.env, name)}), got "
                    f"{getattr(stage.env, name)}: the policy is evaluated with one value"
                )
        num_envs = stage.ppo(self.ppo).num_envs
        if stage.authors_envs > num_envs:
            raise ConfigError(
                f"TrainConfig.stages[{index}].authors_envs must be at most the stage's "
                f"{num_envs} environments, got {stage.authors_envs}"
            )
        if stage.authors_envs and self.ppo.resets_per_step:
            raise ConfigError(
                f"TrainConfig.stages[{index}].authors_envs needs ppo.resets_per_step = 0 "
                f"(shared resets have no single environment's rules), got "
                f"{self.ppo.resets_per_step}"
            )

    @property
    def legs(self) -> tuple[Leg, ...]:
        """The run in order: every candidate through the selection stages (and the first
        ``selection.extra_iterations`` of the next), then the chosen one through the rest
        (without selection: the stages, by candidate 0)."""
        if self.selection.candidates == 1:
            return tuple(Leg(0, s) for s in range(len(self.stages)))
        chosen, extra = self.selection.stages, self.selection.extra_iterations
        candidate_legs = [Leg(None, s) for s in range(chosen)]
        if extra:
            candidate_legs.append(Leg(None, chosen, 0, extra))
        return tuple(
            dataclasses.replace(leg, candidate=c)
            for c in range(self.selection.candidates)
            for leg in candidate_legs
        ) + tuple(
            Leg(None, s, extra if s == chosen else 0) for s in range(chosen, len(self.stages))
        )

    @property
    def total_iterations(self) -> int:
        """PPO iterations of the whole run, every candidate counted."""
        return sum(leg.end(self.stages) - leg.start for leg in self.legs)

    def extended(self, iterations: int = 0, max_minutes: float | None = None) -> TrainConfig:
        """This run made longer: ``iterations`` more for its last stage and, if given, a
        new wall-time limit ``max_minutes`` (over all its sessions). Nothing else changes:
        the learning-rate schedule keeps its length ``ppo.total_iterations`` (past it the
        rate stays at its final value), so the first iterations are the same floats.

        (Candidate selection never trains the last stage: the added iterations go to the
        one learner that trains it.)

        Raises:
          ConfigError: a negative or huge count, or a bad ``max_minutes``.
        """
        check_range("TrainConfig.extended", "iterations", iterations, 0, 10**7, integer=True)
        stages = self.stages
        if iterations:
            last = stages[-1]
            longer = dataclasses.replace(last, iterations=last.iterations + iterations)
            stages = (*stages[:-1], longer)
        minutes = self.max_minutes if max_minutes is None else max_minutes
        return dataclasses.replace(self, stages=stages, max_minutes=minutes)

    def with_policy_fields(self, **values: Any) -> TrainConfig:
        """This config with the :data:`~rvojax.env.POLICY_FIELDS` in ``values`` (e.g.
        ``observation_judges_velocity=True``) set on its environment and on every stage's
        own: a policy is trained and evaluated with one value of each.

        Raises:
          ConfigError: a name in ``values`` is not a policy field.
        """
        unknown = sorted(set(values) - set(POLICY_FIELDS))
        if unknown:
            raise ConfigError(
                f"TrainConfig.with_policy_fields: {unknown} are not policy fields; "
                f"policy fields: {list(POLICY_FIELDS)}"
            )
        stages = tuple(
            stage
            if stage.env is None
            else dataclasses.replace(stage, env=stage.env.replace(**values))
            for stage in self.stages
        )
        return dataclasses.replace(self, env=self.env.replace(**values), stages=stages)

    def continues(self, recorded: TrainConfig) -> bool:
        """Whether this config can resume a run written with ``recorded``: the same, or
        :meth:`extended` from it (a longer last stage, another wall-time limit)."""
        if len(self.stages) != len(recorded.stages):
            return False
        extra = self.stages[-1].iterations - recorded.stages[-1].iterations
        if extra < 0:
            return False
        unlimited = lambda config: dataclasses.replace(config, max_minutes=None)
        return unlimited(self) == unlimited(recorded.extended(extra))


# The scene mixture of the default's stage 3 and of the fine-tunes: the share of each
# other scene's episodes (the circle gets the rest) and the pool the random and obstacle
# layouts are drawn from.
SCENE_MIXTURE: dict[str, Any] = dict(
    random_fraction=0.3, corridor_fraction=0.15, obstacle_fraction=0.15, layout_pool=4096
)


def default_config(**overrides: Any) -> TrainConfig:
    """rvojax's fast preset (what ``python train.py`` runs). One long function on
    purpose: every choice of the preset, with its reason, in one place.

    Differs from the authors' setting (:func:`paper_config`) where it measurably trains
    faster or better on a CPU (README "Deviations"): many small PPO iterations (8 envs x
    64 steps) at a higher, annealed learning rate; a smaller network (GRU 64, MLPs
    128x128); collided robots are removed from the episode with a -10 reward instead of
    restarting the whole episode, and the collision step keeps the value of the state it
    left (``PPOConfig.collision_bootstrap``); the observation judges the robot's velocity,
    not its last command (``EnvParams.observation_judges_velocity``); random scenario
    rotation; a long third stage with 10-20 robots in 16 environments at half the
    learning rate, on a mixture of circle, random, corridor and obstacle scenes, 4 of the
    16 environments under the authors' rules, trained with the evaluation's safety
    margin, paid for by skipping minibatches of idle robot slots; validation (100 circle
    and 100 random episodes) and the kept policies use a moving average of the
    parameters; three candidate learners run stages 1-2 and the best by validation trains
    stage 3.

    The run is a fixed number of iterations (3 x 900 for the candidates, then 1,000 of
    stage 3: 3,700), never a wall-time cap, so a slow or loaded machine trains the same
    floats. The learning-rate schedule anneals over 4,900 iterations, as in the
    :func:`circles_config` recipe this one grew from (its shipped run was 4,900
    iterations long), so a learner, which runs 1,900 of them, ends at 65 % of its initial
    rate; ``python train.py --resume DIR --extend-iterations N`` continues stage
    3.
    """
    train_env = EnvParams.train(
        reset_on_collision=False,
        remove_collided=True,
        reward=RewardParams(collision_penalty=-10.0),
        # Judged against its own previous command, the deterministic mean beside parked
        # robots cycles on the observation's r_e and turns in place until the episode
        # times out (docs/method.md section 3).
        observation_judges_velocity=True,
    )
    # Stage 3 observes with the evaluation's virtual radius but still counts a collision
    # at the training distance, so the policy visits (and learns to leave) the band
    # inside its margin; with the training radius that band was always a collision, and
    # at evaluation the policy crept into parked robots there. Longer episodes and the
    # evaluation's goal tolerance let it see the crowded end of a 20-robot episode.
    evaluation = EnvParams.evaluation()
    stage3_env = train_env.replace(
        safety_margin=evaluation.safety_margin,
        goal_tolerance=evaluation.goal_tolerance,
        max_steps=200,
    )
    stage3_envs = 16
    stages = (
        StageConfig(num_robots=4, iterations=300),
        StageConfig(num_robots=10, iterations=600),
        StageConfig(
            num_robots=20,
            min_robots=10,
            iterations=1000,
            lr_scale=0.5,
            env=stage3_env,
            # Twice the batch once the crowd is large: the 20-robot validation rises in
            # fewer iterations, at 1.7x the time per iteration (docs/experiments.md).
            num_envs=stage3_envs,
            # The evaluation's scenes, not the circle alone: a stage 3 on circles leaves
            # random 20-robot crowds far below the circle (docs/experiments.md).
            **SCENE_MIXTURE,
            # A quarter under the authors' rules and mu = 1.0, as the evaluation's
            # authors' conditions: without them a fine-tune on this mixture lost that
            # circle to their one-sided turn clip (docs/experiments.md).
            authors_envs=stage3_envs // 4,
        ),
    )
    ppo = PPOConfig(
        num_envs=8,
        rollout_steps=64,
        epochs=4,
        minibatches=4,
        skip_idle_minibatches=True,
        actor_lr=1e-3,
        critic_lr=1e-3,
        encoder_lr=1e-3,
        anneal_lr=True,
        total_iterations=4900,
        target_kl=0.02,
        max_grad_norm=0.5,
        # Validation scores, and the run keeps, a moving average of the parameters over
        # about 50 iterations: with 8 x 64-step batches the learner's own parameters
        # swing by about 0.1 in 20-robot success from one validation to the next.
        ema_decay=0.98,
        # A removed robot escapes every shaped penalty ahead of it: in dense mixed
        # scenes a -10 collision costs less than the way round, and without this the
        # mixed stage's success fell while its reward rose (docs/method.md section 6).
        collision_bootstrap=True,
    )
    values: dict[str, Any] = dict(
        name="default",
        seed=0,
        env=train_env,
        network=NetworkConfig(gru_hidden=64, actor_hidden=(128, 128), critic_hidden=(128, 128)),
        ppo=ppo,
        stages=stages,
        validation=ValidationConfig(every=100, episodes=100, scenario="circle,random"),
        # Three learners (seeds 0, 1, 2) through stages 1-2, the best by validation
        # continued: single runs of this recipe differ widely, and a learner's rank at the
        # end of stage 2 predicts its final rank; stages 1-2 cost about 7.5 minutes per
        # candidate on 2 cores (docs/experiments.md has the runs behind this choice).
        selection=SelectionConfig(candidates=3, stages=2),
    )
    values.update(overrides)
    return TrainConfig(**values)


def circles_config(**overrides: Any) -> TrainConfig:
    """The ``default`` recipe before its third stage met other scenes (the default until
    2026-12-25, and the root of the shipped ``scenes`` -> ``refined`` -> ``steady``
    fine-tunes): stage 3 on circles only, validated on circles, the observation judging
    the last command, a collision step valued at zero.
    """
    base = default_config()
    none = {field: type(value)(0) for field, value in SCENE_MIXTURE.items()}
    circle_stage = dataclasses.replace(base.stages[2], **none, authors_envs=0)
    circles = dataclasses.replace(
        base,
        name="circles",
        stages=(*base.stages[:2], circle_stage),
        ppo=dataclasses.replace(base.ppo, collision_bootstrap=False),
        validation=dataclasses.replace(base.validation, scenario="circle"),
    ).with_policy_fields(observation_judges_velocity=False)
    return dataclasses.replace(circles, **overrides)


def gpu_config(**overrides: Any) -> TrainConfig:
    """The ``default`` recipe at an accelerator's batch width: 512 environments per
    iteration (1,024 in stage 3) instead of 8 (16), i.e. 64x the samples per iteration.

    Scaled so the number of optimiser steps per stage stays about the default's (stage 1:
    40 iterations x 4 epochs x 32 minibatches = 5,120 Adam steps against 300 x 4 x 4 =
    4,800) while each minibatch holds 8x the samples (the gradient noise, not the step
    count, is what a wide batch buys), at the default's learning rates. The moving
    average spans about 10 iterations (each one is 64 of the default's), validation and
    checkpoints come every 10 iterations, there is no candidate selection (train seeds
    together with ``--sweep seeds=0:4`` instead), and the auto-reset draws 64 shared reset
    states per step (``ppo.resets_per_step``) instead of one per environment, so no
    stage-3 environment runs under the authors' rules (a shared reset state belongs to no
    one environment). Runs unchanged on a CPU, slowly (BENCHMARKS.md "Scaling" gives the
    time per iteration).
    """
    base = default_config()
    stage3 = base.stages[2]
    stages = (
        dataclasses.replace(base.stages[0], iterations=40),
        dataclasses.replace(base.stages[1], iterations=80),
        dataclasses.replace(
            stage3,
            iterations=120,
            num_envs=64 * stage3.num_envs,
            # Shared resets (below) carry no one environment's rules.
            authors_envs=0,
        ),
    )
    ppo = dataclasses.replace(
        base.ppo,
        num_envs=64 * base.ppo.num_envs,
        minibatches=8 * base.ppo.minibatches,
        total_iterations=sum(stage.iterations for stage in stages),
        ema_decay=0.9,
        # Optimistic resets: 64 shared reset draws per step instead of one per
        # environment; about 6-14 of 1,024 episodes end in a step, more in time-limit
        # waves (BENCHMARKS.md section 1 counts the shared ones).
        resets_per_step=64,
    )
    values: dict[str, Any] = dict(
        name="gpu",
        ppo=ppo,
        stages=stages,
        validation=ValidationConfig(every=10, episodes=100),
        selection=SelectionConfig(),
        checkpoint_every=10,
    )
    values.update(overrides)
    return dataclasses.replace(base, **values)


def scenes_config(**overrides: Any) -> TrainConfig:
    """Fine-tune the shipped ``circles`` policy on mixed scenes: 800 iterations of the
    ``circles`` stage 3 (10-20 robots and its simulator settings) on 32 environments, twice
    the stage's 16, with 30 % of the episodes from the random scenario, 15 % from the
    randomised corridor, 15 % from the obstacle scene and the rest from the circle, 8 of
    the 32 environments under the authors'-simulator rules and their ``mu = 1.0``, at a
    twentieth of the learning rate (annealed over the 800 iterations), validated on
    random episodes every 100 iterations. No candidate selection: there is one starting
    point.
    """
    base = circles_config()
    # Twice the stage's batch at the same rate and iteration count: random 20 robots
    # 0.71-0.73 over 500 held-out episodes on three seeds, against 0.62-0.68 from 16.
    num_envs = 2 * base.stages[2].num_envs
    stage = dataclasses.replace(
        base.stages[2],
        # Half the rate for twice the samples of the first 400 x 0.1: every seed gained
        # at 20 robots in circle and random, and validation no longer drifts down.
        iterations=800,
        lr_scale=0.05,
        **SCENE_MIXTURE,
        num_envs=num_envs,
        # A quarter of the environments under the authors' rules and mu = 1.0: without
        # them the fine-tune loses the authors'-conditions circle (20 robots 0.86 ->
        # 0.52) to the one-sided turn clip at mu = 1.0 (docs/experiments.md).
        authors_envs=num_envs // 4,
    )
    values: dict[str, Any] = dict(
        name="scenes",
        init_policy="circles",
        stages=(stage,),
        ppo=dataclasses.replace(base.ppo, total_iterations=stage.iterations),
        selection=SelectionConfig(),
        validation=ValidationConfig(every=100, episodes=100, scenario="random"),
        checkpoint_every=100,
    )
    values.update(overrides)
    return dataclasses.replace(base, **values)


def refined_config(**overrides: Any) -> TrainConfig:
    """Refine the shipped ``scenes`` policy: the ``scenes`` fine-tune run twice more from
    its result, each time 400 iterations on a learning-rate schedule of its own (a
    twentieth of the rate, annealed over the 400) with fresh optimiser states, the second
    from the first's moving average (``StageConfig.restart_schedule``); the same
    mixture, batch and validation, which here only monitors: the run hands over its
    final policy (``ValidationConfig.keep``).
    """
    scenes = scenes_config()
    # Each schedule from the one before's end: random 20 robots 0.78-0.81 over 500
    # held-out episodes on two seeds, against 0.73-0.77 after the first stage alone (four
    # seeds) and 0.73 at the start, the circle holding; a third pass moved the median no
    # further (docs/experiments.md).
    first = dataclasses.replace(scenes.stages[0], iterations=400)
    second = dataclasses.replace(first, restart_schedule=first.iterations)
    values: dict[str, Any] = dict(
        name="refined",
        init_policy="scenes",
        stages=(first, second),
        ppo=dataclasses.replace(scenes.ppo, total_iterations=first.iterations),
        # The run's final policy, not the best-validated one: on three seeds it matched
        # or beat the pick at random 20 robots (0.80-0.81 against 0.73-0.81 over 500
        # held-out episodes) and beat it in the corridor (docs/experiments.md).
        validation=dataclasses.replace(scenes.validation, keep="final"),
    )
    values.update(overrides)
    return dataclasses.replace(scenes, **values)


def steady_config(**overrides: Any) -> TrainConfig:
    """Fine-tune the shipped ``refined`` policy with its observation judging its velocity
    (``EnvParams.observation_judges_velocity``): one stage of the ``refined`` recipe, 400
    iterations on the same mixture, batch and rate schedule, handing over its final
    policy. Without the switch the observation's ``r_e`` judges the policy's own previous
    command, and beside parked robots the deterministic mean cycles on it, turning in
    place until the episode times out (docs/method.md section 3).
    """
    refined = refined_config()
    first = refined.stages[0]
    one = dataclasses.replace(
        refined, stages=(dataclasses.replace(first, env=first.env_params(refined.env)),)
    )
    steady = one.with_policy_fields(observation_judges_velocity=True)
    values: dict[str, Any] = dict(name="steady", init_policy="refined")
    values.update(overrides)
    return dataclasses.replace(steady, **values)


def paper_config(**overrides: Any) -> TrainConfig:
    """The authors' setting: paper-sized network, full-batch PPO with their learning
    rates and iteration counts, 4 robots for 250 epochs then 10 robots for 1500."""
    values: dict[str, Any] = dict(
        name="paper",
        network=NetworkConfig.paper(),
        ppo=PPOConfig.paper(),
        stages=(
            StageConfig(num_robots=4, iterations=250, random_rotation=False),
            StageConfig(num_robots=10, iterations=1500, random_rotation=False),
        ),
        validation=ValidationConfig(every=50),
        checkpoint_every=50,
    )
    values.update(overrides)
    return TrainConfig(**values)


def smoke_config(**overrides: Any) -> TrainConfig:
    """A tiny run (seconds) exercising every code path: two stages, validation, checkpoints."""
    env = overrides.get("env", EnvParams())
    values: dict[str, Any] = dict(
        name="smoke",
        network=NetworkConfig(gru_hidden=16, actor_hidden=(32,), critic_hidden=(32,)),
        ppo=PPOConfig(num_envs=4, rollout_steps=16, epochs=1, minibatches=2, ema_decay=0.5),
        # The second stage has its own simulator settings (short episodes), so the
        # tests see a stage switch the environment as well as the scenario.
        stages=(
            StageConfig(num_robots=2, iterations=2),
            StageConfig(num_robots=3, iterations=2, env=env.replace(max_steps=8)),
        ),
        validation=ValidationConfig(every=2, episodes=2, robots=(3,)),
        checkpoint_every=1,
    )
    values.update(overrides)
    return TrainConfig(**values)


PRESETS = {
    "circles": circles_config,
    "default": default_config,
    "gpu": gpu_config,
    "paper": paper_config,
    "refined": refined_config,
    "scenes": scenes_config,
    "smoke": smoke_config,
    "steady": steady_config,
}

# One line per preset for ``train.py --help``; a test keeps it in step with PRESETS.
PRESET_SUMMARIES = {
    "circles": "the default before its third stage met other scenes; root of the fine-tunes",
    "default": "fast, tuned for a CPU; used when not given",
    "gpu": "the default recipe at 64x the batch, for an accelerator",
    "paper": "the authors' hyperparameters",
    "refined": "the shipped scenes policy fine-tuned twice more, handing over its final policy",
    "scenes": "the shipped circles policy fine-tuned on random, corridor and obstacle scenes",
    "smoke": "seconds, for testing",
    "steady": "the shipped refined policy fine-tuned observing its velocity, not its last command",
}


def preset(name: str, **overrides: Any) -> TrainConfig:
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[name](**overrides)
