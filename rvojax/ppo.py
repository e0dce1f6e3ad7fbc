"""Pure-functional PPO for the shared multi-robot policy (paper section V; docs/method.md
section 6).

Every robot of every environment is one agent of one shared policy. The pieces are pure
functions over named dataclasses:

- :func:`rollout`: ``lax.scan`` over time of the policy and ``vmap`` over environments,
  storing a :class:`Transition` with ``(T, B, N)`` leading axes;
- :func:`compute_gae`: advantages that bootstrap at truncation (time limit, or another
  robot's collision ending the episode) and not at termination;
- :func:`ppo_losses`: clipped surrogate, value loss, entropy, KL;
- :func:`update` with an update rule, one class per algorithm, each building its
  optimisers once: :class:`JointUpdate` (standard PPO: epochs x minibatches of the joint
  loss, KL early stop) or :class:`PaperUpdate` (the paper's two phases: up to 50
  full-batch policy steps with KL early stop, then 50 value steps, each with its own Adam
  and learning rate); ``PPOConfig.update_mode`` names the class (:func:`update_rule`);
- :func:`make_iteration` returns one jittable ``iteration(runner, hypers=None) -> (runner,
  metrics)``; :class:`LearnerHypers` are the settings that may differ between learners
  trained together in one program (``vmap`` over runners and hypers).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from rvojax.env import EnvParams, EnvState, NavigationEnv, vmap_envs
from rvojax.networks import (
    ActorCritic,
    NetworkConfig,
    gaussian_entropy,
    gaussian_log_prob,
    gaussian_sample,
    init_params,
    param_labels,
)
from rvojax.observation import Observation
from rvojax.reward import RewardParams
from rvojax.validation import check_choice, check_range

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """PPO hyperparameters.

    Attributes:
      num_envs: environments stepped in parallel.
      rollout_steps: steps per environment per iteration (``T``).
      gamma: discount.
      gae_lambda: GAE lambda.
      clip_eps: surrogate clip range.
      update_mode: the update algorithm, ``"joint"`` (:class:`JointUpdate`, standard
        PPO: ``epochs`` passes of ``minibatches`` minibatches over the joint loss) or
        ``"paper"`` (:class:`PaperUpdate`, the authors': full-batch policy steps with KL
        early stop, then value steps, separate Adams).
      epochs, minibatches: joint mode's passes and minibatches per pass.
      skip_idle_minibatches: joint mode: each pass shuffles the acting samples (robots
        still navigating) in front of the idle ones (empty slots, arrived or removed
        robots) and skips the minibatches that hold no acting sample. Every acting sample
        is still used once per pass, in minibatches of ``samples / minibatches`` slots;
        a pass costs only as many minibatches as the acting samples fill (3 of 4 in the
        default's 10-20-robot stage, where 53 % of the slots act: BENCHMARKS.md
        section 2).
      policy_iterations, value_iterations: paper mode's ``K_iter`` and ``H_iter``.
      actor_lr, critic_lr: Adam learning rates of the actor head (and log-std) and the
        critic head.
      encoder_lr: learning rate of a shared encoder in joint mode (paper mode updates it
        in both phases, with each phase's rate).
      anneal_lr: decay the learning rates linearly to 10% over ``total_iterations`` PPO
        iterations (counted in iterations, not optimiser steps:
        :func:`learning_rate_factor`).
      total_iterations: the schedule length for ``anneal_lr``.
      value_coef: weight of the value loss in joint mode.
      entropy_coef: weight of the entropy bonus.
      max_grad_norm: global gradient-norm clip (``None``: off).
      target_kl: KL early-stop threshold (``None``: off); updates stop once the
        approximate KL of an epoch (joint) or step (paper) exceeds ``1.5 * target_kl``.
      normalize_advantages: per-minibatch advantage normalisation.
      bootstrap_truncation: bootstrap from the final observation at truncation (the
        authors' code does not).
      collision_bootstrap: a robot's collision step takes the value of the state it
        collided from as its next value, instead of 0: the collided robot counts as
        stuck there, the collision step's reward recurring (so the critic's value of a
        certain collision tends to that reward / (1 - gamma), about -1,000 at a -10
        penalty and gamma 0.99). Off (a collision ends the robot's return, as in the
        authors' code), a robot facing more shaped penalty on its way to the goal than
        the collision penalty (in a dense crowd, a few steps at ``xi <= 0.1``, down to
        -18 each) gains by colliding, and in mixed dense scenes a learner does.
      reward_scale: rewards are multiplied by this before learning.
      ema_decay: per-iteration decay of an exponential moving average of the parameters
        (Polyak averaging), the parameters that validation scores and a run ships; 0
        keeps a copy of the learner's own parameters.
      resets_per_step: reset states drawn per rollout step for the whole batch
        (:meth:`~rvojax.env.NavigationEnv.step_batch`'s optimistic resets), e.g.
        ``num_envs // 16`` for wide batches; 0: one per environment (exact auto-reset).
    """

    num_envs: int = 64
    rollout_steps: int = 64
    gamma: float = 0.99
    gae_lambda: float = 0.97
    clip_eps: float = 0.2
    update_mode: str = "joint"
    epochs: int = 4
    minibatches: int = 4
    skip_idle_minibatches: bool = False
    policy_iterations: int = 50
    value_iterations: int = 50
    actor_lr: float = 3e-4
    critic_lr: float = 1e-3
    encoder_lr: float = 3e-4
    anneal_lr: bool = False
    total_iterations: int = 1000
    value_coef: float = 0.5
    entropy_coef: float = 0.0
    max_grad_norm: float | None = 0.5
    target_kl: float | None = 0.02
    normalize_advantages: bool = True
    bootstrap_truncation: bool = True
    collision_bootstrap: bool = False
    reward_scale: float = 1.0
    ema_decay: float = 0.0
    resets_per_step: int = 0

    def __post_init__(self) -> None:
        o = "PPOConfig"
        for name in (
            "num_envs",
            "rollout_steps",
            "epochs",
            "minibatches",
            "policy_iterations",
            "value_iterations",
            "total_iterations",
        ):
            check_range(o, name, getattr(self, name), 1, 10**7, integer=True)
        check_range(o, "resets_per_step", self.resets_per_step, 0, 10**7, integer=True)
        check_range(o, "gamma", self.gamma, 0.0, 1.0)
        check_range(o, "gae_lambda", self.gae_lambda, 0.0, 1.0)
        check_range(o, "clip_eps", self.clip_eps, 0.0, 10.0, low_open=True)
        check_choice(o, "update_mode", self.update_mode, ("joint", "paper"))
        for name in ("actor_lr", "critic_lr", "encoder_lr"):
            check_range(o, name, getattr(self, name), 0.0, 1.0)
        check_range(o, "value_coef", self.value_coef, 0.0, 1e3)
        check_range(o, "entropy_coef", self.entropy_coef, 0.0, 1e3)
        check_range(o, "reward_scale", self.reward_scale, 0.0, 1e3, low_open=True)
        check_range(o, "ema_decay", self.ema_decay, 0.0, 1.0, high_open=True)
        if self.max_grad_norm is not None:
            check_range(o, "max_grad_norm", self.max_grad_norm, 0.0, 1e6, low_open=True)
        if self.target_kl is not None:
            check_range(o, "target_kl", self.target_kl, 0.0, 1e3, low_open=True)

    @classmethod
    def paper(cls, **overrides: Any) -> PPOConfig:
        """The authors' settings (docs/method.md section 6 / paper Table II): full-batch, 450 steps
        per robot per epoch, actor lr 4e-6, critic lr 5e-5, 50 + 50 iterations, KL 0.01,
        no advantage normalisation, no truncation bootstrap, no gradient clipping."""
        values = dict(
            num_envs=1,
            rollout_steps=450,
            update_mode="paper",
            actor_lr=4e-6,
            critic_lr=5e-5,
            encoder_lr=5e-5,
            target_kl=0.01,
            normalize_advantages=False,
            bootstrap_truncation=False,
            max_grad_norm=None,
            gae_lambda=0.97,
        )
        values.update(overrides)
        return cls(**values)


@struct.dataclass
class Transition:
    """One rollout step of every robot; leading axes ``(B, N)`` (``(T, B, N)`` stacked).

    Attributes:
      obs: the observation acted on.
      action: ``(..., 2)`` the sampled action.
      log_prob: ``(...)`` its log-probability under the behaviour policy.
      value: ``(...)`` the critic's value of ``obs``.
      reward: ``(...)`` reward received (scaled).
      terminated, truncated: ``(...)`` bool, from the environment.
      collided: ``(...)`` bool, the robot collided at this step (terminated with it).
      acting: ``(...)`` bool, the robot was moving: a real learning sample.
      final_obs: observation after the step before any auto-reset (truncation bootstrap).
    """

    obs: Observation
    action: Array
    log_prob: Array
    value: Array
    reward: Array
    terminated: Array
    truncated: Array
    collided: Array
    acting: Array
    final_obs: Observation


@struct.dataclass
class EpisodeCounters:
    """Outcomes of the episodes that ended during one iteration (summed over envs)."""

    episodes: Array
    successes: Array
    collisions: Array
    length_sum: Array


@struct.dataclass
class TrainState:
    """Learner state: parameters, their moving average (``PPOConfig.ema_decay``) and the
    optimiser states (one per Adam)."""

    params: Any
    opt_states: tuple[Any, ...]
    iteration: Array
    ema_params: Any


@struct.dataclass
class Runner:
    """Everything one PPO iteration carries: learner, environments and PRNG key."""

    train_state: TrainState
    env_state: EnvState
    obs: Observation
    key: Array
    env_steps: Array


@struct.dataclass
class LearnerHypers:
    """A learner's own settings, as arrays, so learners that differ only in them train in
    one compiled program (``vmap`` over stacked runners and hypers; leading axis ``L``).

    Attributes:
      lr_scale: ``()`` multiplies every learning rate (on top of the schedule and the
        stage's ``lr_scale``); Adam's step is linear in the rate.
      entropy_coef: ``()`` replaces ``PPOConfig.entropy_coef``.
      reward: replaces the simulator's reward constants (``EnvParams.reward``).
    """

    lr_scale: Array
    entropy_coef: Array
    reward: RewardParams

    @classmethod
    def of(cls, config: PPOConfig, env_params: EnvParams, lr_scale: float = 1.0) -> LearnerHypers:
        """The hypers that reproduce ``config`` and ``env_params`` (``lr_scale`` 1)."""
        return cls(
            lr_scale=jnp.asarray(lr_scale, jnp.float32),
            entropy_coef=jnp.asarray(config.entropy_coef, jnp.float32),
            reward=jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), env_params.reward),
        )


def _lr_factor(config: PPOConfig, iteration: Array, hypers: LearnerHypers | None) -> Array:
    factor = learning_rate_factor(config, iteration)
    return factor if hypers is None else factor * hypers.lr_scale


def _entropy_coef(config: PPOConfig, hypers: LearnerHypers | None) -> float | Array:
    return config.entropy_coef if hypers is None else hypers.entropy_coef


def learning_rate_factor(config: PPOConfig, iteration: Array) -> Array:
    """Multiplier of the base learning rates in PPO iteration ``iteration`` (0-based).

    With ``anneal_lr``, linear from 1 to 0.1 over ``total_iterations``, then 0.1; else 1.
    Indexed by the PPO iteration rather than by optimiser steps: skipped idle minibatches
    and KL-stopped epochs take no step, so a schedule on Adam's step count lags behind
    the run (by about a factor of two in the default preset).
    """
    if not config.anneal_lr:
        return jnp.ones((), jnp.float32)
    progress = jnp.clip(jnp.asarray(iteration, jnp.float32) / config.total_iterations, 0.0, 1.0)
    return 1.0 - 0.9 * progress


def _adam(lr: float, config: PPOConfig) -> optax.GradientTransformation:
    clip = [optax.clip_by_global_norm(config.max_grad_norm)] if config.max_grad_norm else []
    return optax.chain(*clip, optax.adam(lr, eps=1e-5))


def sample_action(
    network: ActorCritic, params: Any, obs: Observation, key: Array
) -> tuple[Array, Array, Array]:
    """Sample ``a ~ N(mean, exp(log_std))``; returns ``(action, log_prob, value)``."""
    mean, log_std, value = network.apply(params, obs)
    action = gaussian_sample(mean, log_std, key)
    return action, gaussian_log_prob(action, mean, log_std), value


def rollout(
    env: NavigationEnv,
    env_params: EnvParams,
    network: ActorCritic,
    params: Any,
    env_state: EnvState,
    obs: Observation,
    key: Array,
    num_steps: int,
    reward_scale: float = 1.0,
    resets: int = 0,
) -> tuple[EnvState, Observation, Transition, EpisodeCounters]:
    """Run the stochastic policy for ``num_steps`` in every environment (auto-reset,
    with ``resets`` shared reset draws per step: :meth:`NavigationEnv.step_batch`).

    ``env_state``/``obs`` carry a leading env axis ``B``. Returns the final env state and
    observation, the ``(T, B, N)`` transitions and the episode outcomes.
    """

    def one_step(carry, step_key):
        env_state, obs, counters = carry
        k_act, k_env = jax.random.split(step_key)
        action, log_prob, value = sample_action(network, params, obs, k_act)
        next_obs, next_state, reward, terminated, truncated, info = env.step_batch(
            k_env, env_state, action, env_params, resets
        )
        done = info["episode_done"]
        counters = EpisodeCounters(
            episodes=counters.episodes + jnp.sum(done),
            successes=counters.successes + jnp.sum(info["episode_success"]),
            collisions=counters.collisions + jnp.sum(done & jnp.any(info["collided"], axis=-1)),
            length_sum=counters.length_sum + jnp.sum(jnp.where(done, info["episode_length"], 0)),
        )
        transition = Transition(
            obs=obs,
            action=action,
            log_prob=log_prob,
            value=value,
            reward=reward * reward_scale,
            terminated=terminated,
            truncated=truncated,
            collided=info["collided_now"],
            acting=info["acting"],
            final_obs=info["final_observation"],
        )
        return (next_state, next_obs, counters), transition

    zero = jnp.zeros((), jnp.int32)
    counters = EpisodeCounters(zero, zero, zero, zero)
    (env_state, obs, counters), transitions = jax.lax.scan(
        one_step, (env_state, obs, counters), jax.random.split(key, num_steps)
    )
    return env_state, obs, transitions, counters


def compute_gae(
    reward: Array,
    value: Array,
    terminated: Array,
    truncated: Array,
    final_value: Array,
    last_value: Array,
    gamma: float,
    gae_lambda: float,
) -> tuple[Array, Array]:
    """Generalised advantage estimation over a ``(T, ...)`` rollout.

    At a terminated step the next value is 0; at a truncated step it is
    ``final_value`` (the value of the observation before the reset); otherwise it is
    the next step's ``value`` (``last_value`` after the last step). The recursion is cut
    at both. Returns ``(advantages, returns)``, each ``(T, ...)``.
    """
    next_value = jnp.concatenate([value[1:], last_value[None]], axis=0)
    next_value = jnp.where(truncated, final_value, next_value)
    next_value = jnp.where(terminated, 0.0, next_value)
    delta = reward + gamma * next_value - value
    cut = terminated | truncated

    def backward(advantage, xs):
        delta_t, cut_t = xs
        advantage = delta_t + gamma * gae_lambda * jnp.where(cut_t, 0.0, advantage)
        return advantage, advantage

    _, advantages = jax.lax.scan(backward, jnp.zeros_like(last_value), (delta, cut), reverse=True)
    return advantages, advantages + value


@struct.dataclass
class Batch:
    """Flat learning samples (leading axis = samples); ``weight`` is 1 for real samples."""

    obs: Observation
    action: Array
    log_prob: Array
    advantage: Array
    target: Array
    weight: Array


def _masked_mean(x: Array, weight: Array) -> Array:
    return jnp.sum(x * weight) / jnp.maximum(jnp.sum(weight), 1.0)


def ppo_losses(
    network: ActorCritic, params: Any, batch: Batch, config: PPOConfig
) -> dict[str, Array]:
    """Clipped surrogate, value loss, entropy and diagnostics on one batch.

    Returns a dict with ``policy_loss``, ``value_loss``, ``entropy``, ``approx_kl``
    (the unbiased ``(r - 1) - log r`` estimator) and ``clip_fraction``.
    """
    mean, log_std, value = network.apply(params, batch.obs)
    log_prob = gaussian_log_prob(batch.action, mean, log_std)
    log_ratio = log_prob - batch.log_prob
    ratio = jnp.exp(log_ratio)
    advantage = batch.advantage
    if config.normalize_advantages:
        mu = _masked_mean(advantage, batch.weight)
        sigma = jnp.sqrt(_masked_mean((advantage - mu) ** 2, batch.weight))
        advantage = (advantage - mu) / (sigma + 1e-8)
    clipped = jnp.clip(ratio, 1.0 - config.clip_eps, 1.0 + config.clip_eps)
    surrogate = jnp.minimum(ratio * advantage, clipped * advantage)
    return {
        "policy_loss": -_masked_mean(surrogate, batch.weight),
        "value_loss": 0.5 * _masked_mean((value - batch.target) ** 2, batch.weight),
        "entropy": gaussian_entropy(log_std),
        "approx_kl": _masked_mean((ratio - 1.0) - log_ratio, batch.weight),
        "clip_fraction": _masked_mean(
            (jnp.abs(ratio - 1.0) > config.clip_eps).astype(jnp.float32), batch.weight
        ),
    }


def _apply(
    tx: optax.GradientTransformation, grads: Any, opt_state: Any, params: Any, lr_factor: Array
):
    # Adam's update is linear in the learning rate and its moments do not depend on it,
    # so scaling the update is the same as annealing the rate inside optax.
    updates, opt_state = tx.update(grads, opt_state, params)
    updates = jax.tree.map(lambda u: lr_factor * u, updates)
    return optax.apply_updates(params, updates), opt_state


_LOSS_NAMES = ("policy_loss", "value_loss", "entropy", "approx_kl", "clip_fraction")


def _zero_losses() -> dict[str, Array]:
    return {k: jnp.zeros(()) for k in _LOSS_NAMES}


def _kl_too_far(config: PPOConfig, approx_kl: Array) -> Array:
    """``()`` bool: the KL early stop fires (never without ``target_kl``)."""
    if config.target_kl is None:
        return jnp.array(False)
    return approx_kl > 1.5 * config.target_kl


def _group_mask(groups: tuple[str, ...], params: Any) -> Any:
    """``True`` on the leaves whose :func:`~rvojax.networks.param_labels` is in ``groups``."""
    return jax.tree.map(lambda label: label in groups, param_labels(params))


@dataclasses.dataclass(frozen=True)
class _UpdateRule:
    """What both update algorithms hold: the network, the config, and the optimiser
    transforms built once from the config by the subclass's ``make_optimizers``."""

    network: ActorCritic
    config: PPOConfig
    optimizers: tuple[optax.GradientTransformation, ...] = dataclasses.field(
        init=False, repr=False, compare=False
    )

    def __post_init__(self) -> None:
        object.__setattr__(self, "optimizers", self.make_optimizers(self.config))

    @staticmethod
    def make_optimizers(config: PPOConfig) -> tuple[optax.GradientTransformation, ...]:
        raise NotImplementedError


@dataclasses.dataclass(frozen=True)
class JointUpdate(_UpdateRule):
    """Standard PPO: ``epochs`` passes of ``minibatches`` minibatches over the joint loss
    (surrogate + ``value_coef`` x value loss - ``entropy_coef`` x entropy), stopping after
    the epoch whose mean approximate KL exceeds ``1.5 * target_kl``.

    One Adam with a learning rate per parameter group (encoder, actor, critic), built once
    at construction (:attr:`optimizers`; its labels come from the parameter paths, so no
    parameters are needed). ``rule(train_state, batch, key)`` returns the new train state
    (iteration not advanced: :func:`update` does that) and the epoch-mean losses.
    """

    @staticmethod
    def make_optimizers(config: PPOConfig) -> tuple[optax.GradientTransformation, ...]:
        """``(adam,)``: one ``multi_transform`` over the three parameter groups."""
        transforms = {
            "actor": _adam(config.actor_lr, config),
            "critic": _adam(config.critic_lr, config),
            "encoder": _adam(config.encoder_lr, config),
        }
        return (optax.multi_transform(transforms, param_labels),)

    def _loss(
        self, params: Any, minibatch: Batch, entropy_coef: float | Array
    ) -> tuple[Array, dict[str, Array]]:
        config = self.config
        losses = ppo_losses(self.network, params, minibatch, config)
        total = (
            losses["policy_loss"]
            + config.value_coef * losses["value_loss"]
            - entropy_coef * losses["entropy"]
        )
        return total, losses

    def _minibatch_step(
        self, lr_factor: Array, entropy_coef, carry: tuple[Any, Any], minibatch: Batch
    ):
        """One Adam step on ``minibatch``; returns ``(carry, (losses, stepped))``."""
        (tx,) = self.optimizers

        def step(carry, minibatch):
            params, opt_state = carry
            grads, losses = jax.grad(self._loss, has_aux=True)(params, minibatch, entropy_coef)
            params, opt_state = _apply(tx, grads, opt_state, params, lr_factor)
            return (params, opt_state), losses

        if not self.config.skip_idle_minibatches:
            carry, losses = step(carry, minibatch)
            return carry, (losses, jnp.array(True))
        # An all-idle minibatch would still move Adam's moments and the parameters.
        has_samples = jnp.any(minibatch.weight > 0)
        carry, losses = jax.lax.cond(
            has_samples, step, lambda carry, _: (carry, _zero_losses()), carry, minibatch
        )
        return carry, (losses, has_samples)

    def _epoch(
        self, batch: Batch, lr_factor: Array, entropy_coef, operand: tuple[Any, Any], key: Array
    ):
        """One shuffled pass over ``batch``: ``(params, opt_state, mean losses)``."""
        config = self.config
        params, opt_state = operand
        num = batch.weight.shape[0]
        size = num // config.minibatches
        order = jax.random.permutation(key, num)
        if config.skip_idle_minibatches:
            # Stable sort: acting samples first, each group still randomly ordered.
            order = order[jnp.argsort(batch.weight[order] <= 0, stable=True)]
        order = order[: size * config.minibatches]
        shuffled = jax.tree.map(
            lambda x: x[order].reshape((config.minibatches, size, *x.shape[1:])), batch
        )
        (params, opt_state), (losses, ran) = jax.lax.scan(
            lambda carry, minibatch: self._minibatch_step(
                lr_factor, entropy_coef, carry, minibatch
            ),
            (params, opt_state),
            shuffled,
        )
        weight = ran.astype(jnp.float32)
        mean = lambda x: jnp.sum(x * weight) / jnp.maximum(weight.sum(), 1.0)
        return params, opt_state, jax.tree.map(mean, losses)

    def __call__(
        self,
        train_state: TrainState,
        batch: Batch,
        key: Array,
        hypers: LearnerHypers | None = None,
    ) -> tuple[TrainState, dict[str, Array]]:
        lr_factor = _lr_factor(self.config, train_state.iteration, hypers)
        entropy_coef = _entropy_coef(self.config, hypers)

        def epoch(carry, epoch_key):
            params, opt_state, stopped, epochs_done = carry
            params, opt_state, losses = jax.lax.cond(
                stopped,
                lambda operand: (*operand, _zero_losses()),
                lambda operand: self._epoch(batch, lr_factor, entropy_coef, operand, epoch_key),
                (params, opt_state),
            )
            too_far = _kl_too_far(self.config, losses["approx_kl"])
            epochs_done = epochs_done + (~stopped).astype(jnp.int32)
            return (params, opt_state, stopped | too_far, epochs_done), (losses, ~stopped)

        init = (
            train_state.params,
            train_state.opt_states[0],
            jnp.array(False),
            jnp.zeros((), jnp.int32),
        )
        (params, opt_state, _, epochs_done), (losses, ran) = jax.lax.scan(
            epoch, init, jax.random.split(key, self.config.epochs)
        )
        weights = ran.astype(jnp.float32)
        metrics = jax.tree.map(
            lambda x: jnp.sum(x * weights) / jnp.maximum(weights.sum(), 1.0), losses
        )
        metrics["update_epochs"] = epochs_done
        return train_state.replace(params=params, opt_states=(opt_state,)), metrics


@dataclasses.dataclass(frozen=True)
class PaperUpdate(_UpdateRule):
    """The authors' two phases on the full batch: up to ``policy_iterations`` policy steps
    (surrogate - ``entropy_coef`` x entropy), stopping before the step whose approximate KL
    exceeds ``1.5 * target_kl``, then ``value_iterations`` value steps.

    Two Adams, built once at construction (:attr:`optimizers`): an actor Adam over
    {encoder, actor} and a critic Adam over {encoder, critic}, as the authors' two PyTorch
    optimisers over a shared encoder. ``rule(train_state, batch, key)`` as
    :class:`JointUpdate`'s (``key`` unused: no shuffling).
    """

    @staticmethod
    def make_optimizers(config: PPOConfig) -> tuple[optax.GradientTransformation, ...]:
        """``(actor_adam, critic_adam)``, each masked to its parameter groups."""
        return (
            optax.masked(
                _adam(config.actor_lr, config),
                functools.partial(_group_mask, ("actor", "encoder")),
            ),
            optax.masked(
                _adam(config.critic_lr, config),
                functools.partial(_group_mask, ("critic", "encoder")),
            ),
        )

    def _policy_phase(
        self, params: Any, opt_state: Any, batch: Batch, lr_factor: Array, entropy_coef
    ):
        """``(params, opt_state, steps taken, losses of the last step evaluated)``."""
        network, config = self.network, self.config
        actor_tx = self.optimizers[0]

        def policy_loss(params):
            losses = ppo_losses(network, params, batch, config)
            return losses["policy_loss"] - entropy_coef * losses["entropy"], losses

        def policy_cond(carry):
            _, _, i, kl_exceeded, _ = carry
            return (i < config.policy_iterations) & ~kl_exceeded

        def policy_body(carry):
            params, opt_state, i, _, _ = carry
            grads, losses = jax.grad(policy_loss, has_aux=True)(params)
            # Spinning-up style: stop before stepping once the policy has moved too far.
            exceeded = _kl_too_far(config, losses["approx_kl"])
            new_params, new_state = _apply(actor_tx, grads, opt_state, params, lr_factor)
            params = jax.tree.map(lambda a, b: jnp.where(exceeded, a, b), params, new_params)
            opt_state = jax.tree.map(lambda a, b: jnp.where(exceeded, a, b), opt_state, new_state)
            return params, opt_state, i + (~exceeded).astype(jnp.int32), exceeded, losses

        first = ppo_losses(network, params, batch, config)
        params, opt_state, steps, _, last = jax.lax.while_loop(
            policy_cond,
            policy_body,
            (params, opt_state, jnp.zeros((), jnp.int32), jnp.array(False), first),
        )
        return params, opt_state, steps, last

    def __call__(
        self,
        train_state: TrainState,
        batch: Batch,
        key: Array,
        hypers: LearnerHypers | None = None,
    ) -> tuple[TrainState, dict[str, Array]]:
        del key  # full-batch: no shuffling
        network, config = self.network, self.config
        critic_tx = self.optimizers[1]
        actor_state, critic_state = train_state.opt_states
        lr_factor = _lr_factor(config, train_state.iteration, hypers)
        params, actor_state, policy_steps, last = self._policy_phase(
            train_state.params, actor_state, batch, lr_factor, _entropy_coef(config, hypers)
        )

        def value_loss(params):
            losses = ppo_losses(network, params, batch, config)
            return losses["value_loss"], losses

        def value_body(_, carry):
            params, opt_state = carry
            grads, _ = jax.grad(value_loss, has_aux=True)(params)
            return _apply(critic_tx, grads, opt_state, params, lr_factor)

        params, critic_state = jax.lax.fori_loop(
            0, config.value_iterations, value_body, (params, critic_state)
        )
        metrics = dict(last)
        metrics["update_epochs"] = policy_steps
        return train_state.replace(params=params, opt_states=(actor_state, critic_state)), metrics


UpdateRule = JointUpdate | PaperUpdate

# The class of each ``PPOConfig.update_mode``: the config names the algorithm, the class
# is it (each with its own optimisers); nothing downstream looks at the name again.
UPDATE_RULES: dict[str, type[JointUpdate] | type[PaperUpdate]] = {
    "joint": JointUpdate,
    "paper": PaperUpdate,
}


def update_rule(network: ActorCritic, config: PPOConfig) -> UpdateRule:
    """The update algorithm ``config.update_mode`` selects, its optimisers built once."""
    return UPDATE_RULES[config.update_mode](network, config)


def make_optimizers(config: PPOConfig) -> tuple[optax.GradientTransformation, ...]:
    """The Adam optimisers of ``config``'s update rule (:meth:`JointUpdate.make_optimizers`
    or :meth:`PaperUpdate.make_optimizers`); they need no parameters."""
    return UPDATE_RULES[config.update_mode].make_optimizers(config)


def init_train_state(config: PPOConfig, params: Any) -> TrainState:
    """A fresh learner at ``params``: optimiser states of ``config``'s update rule,
    iteration 0, the moving average at ``params``."""
    return TrainState(
        params=params,
        opt_states=tuple(tx.init(params) for tx in make_optimizers(config)),
        iteration=jnp.zeros((), jnp.int32),
        ema_params=params,
    )


def update(
    rule: UpdateRule,
    train_state: TrainState,
    batch: Batch,
    key: Array,
    hypers: LearnerHypers | None = None,
) -> tuple[TrainState, dict[str, Array]]:
    """One PPO update on a flat :class:`Batch` with ``rule`` (:func:`update_rule`), then
    the next iteration. ``train_state.opt_states`` must be ``rule``'s (same config);
    ``hypers`` (None: the config's own) override the learning rates and entropy weight."""
    new_state, metrics = rule(train_state, batch, key, hypers)
    return new_state.replace(iteration=train_state.iteration + 1), metrics


def make_batch(
    network: ActorCritic,
    params: Any,
    transitions: Transition,
    last_obs: Observation,
    config: PPOConfig,
) -> Batch:
    """GAE over a ``(T, B, N)`` rollout, flattened to learning samples."""
    _, _, last_value = network.apply(params, last_obs)
    if config.bootstrap_truncation:
        _, _, final_value = network.apply(params, transitions.final_obs)
    else:
        final_value = jnp.zeros_like(transitions.value)
    truncated = (
        transitions.truncated
        if config.bootstrap_truncation
        else jnp.zeros_like(transitions.truncated)
    )
    # Without bootstrapping, a truncated step is treated like a terminal one (the
    # authors' behaviour): cut the recursion, next value 0.
    terminated = transitions.terminated | (transitions.truncated & ~config.bootstrap_truncation)
    if config.collision_bootstrap:
        # A collision step as a truncation whose final value is the robot's own value.
        collided = transitions.collided
        terminated = terminated & ~collided
        truncated = truncated | collided
        final_value = jnp.where(collided, transitions.value, final_value)
    advantages, targets = compute_gae(
        transitions.reward,
        transitions.value,
        terminated,
        truncated,
        final_value,
        last_value,
        config.gamma,
        config.gae_lambda,
    )

    def flat(x: Array) -> Array:
        return x.reshape((-1, *x.shape[3:]))

    return Batch(
        obs=jax.tree.map(flat, transitions.obs),
        action=flat(transitions.action),
        log_prob=flat(transitions.log_prob),
        advantage=flat(advantages),
        target=flat(targets),
        weight=flat(transitions.acting).astype(jnp.float32),
    )


def update_ema(average: Any, params: Any, decay: float) -> Any:
    """One Polyak step ``decay * average + (1 - decay) * params`` (``decay`` 0: params)."""
    return jax.tree.map(lambda a, p: decay * a + (1.0 - decay) * p, average, params)


def make_iteration(
    env: NavigationEnv,
    env_params: EnvParams,
    network_config: NetworkConfig,
    config: PPOConfig,
):
    """``iteration(runner, hypers=None) -> (runner, metrics)``: one rollout and one
    update, jittable; ``vmap`` it over stacked runners and :class:`LearnerHypers` to
    train many learners in one program. Without ``hypers`` the config's own settings are
    compiled in as constants (the single-learner program).

    ``metrics`` holds losses, episode outcomes (``episodes``, ``successes``,
    ``collisions``, ``length_sum``) and ``mean_reward`` per acting robot-step.
    """
    network = ActorCritic(network_config)
    rule = update_rule(network, config)

    def iteration(
        runner: Runner, hypers: LearnerHypers | None = None
    ) -> tuple[Runner, dict[str, Array]]:
        train_state = runner.train_state
        key, k_roll, k_update = jax.random.split(runner.key, 3)
        env_state, obs, transitions, counters = rollout(
            env,
            env_params if hypers is None else env_params.replace(reward=hypers.reward),
            network,
            train_state.params,
            runner.env_state,
            runner.obs,
            k_roll,
            config.rollout_steps,
            config.reward_scale,
            config.resets_per_step,
        )
        batch = make_batch(network, train_state.params, transitions, obs, config)
        train_state, metrics = update(rule, train_state, batch, k_update, hypers)
        train_state = train_state.replace(
            ema_params=update_ema(train_state.ema_params, train_state.params, config.ema_decay)
        )
        acting = transitions.acting.astype(jnp.float32)
        metrics.update(
            episodes=counters.episodes,
            successes=counters.successes,
            collisions=counters.collisions,
            length_sum=counters.length_sum,
            mean_reward=jnp.sum(transitions.reward * acting)
            / jnp.maximum(acting.sum(), 1.0)
            / config.reward_scale,
            samples=acting.sum(),
        )
        steps = runner.env_steps + config.rollout_steps * env_state.step.shape[0]
        return Runner(train_state, env_state, obs, key, steps), metrics

    return iteration


def init_runner(
    env: NavigationEnv,
    env_params: EnvParams,
    config: PPOConfig,
    train_state: TrainState,
    key: Array,
    env_steps: Array | int = 0,
) -> Runner:
    """Fresh environments (``config.num_envs`` of them) around an existing learner."""
    k_reset, key = jax.random.split(key)
    obs, env_state = vmap_envs(env.reset, env_params)(jax.random.split(k_reset, config.num_envs))
    return Runner(train_state, env_state, obs, key, jnp.asarray(env_steps, jnp.int32))


def make_train(
    env: NavigationEnv,
    env_params: EnvParams,
    network_config: NetworkConfig,
    config: PPOConfig,
    num_iterations: int,
):
    """purejaxrl-style whole run: ``train(key) -> (runner, metrics)`` with metrics
    stacked over ``num_iterations``. Jittable and vmappable over keys (many seeds in one
    compile)."""
    iteration = make_iteration(env, env_params, network_config, config)

    def train(key: Array) -> tuple[Runner, dict[str, Array]]:
        k_init, k_run = jax.random.split(key)
        params = init_params(network_config, k_init, env.kappa)
        runner = init_runner(env, env_params, config, init_train_state(config, params), k_run)
        return jax.lax.scan(lambda r, _: iteration(r), runner, None, length=num_iterations)

    return train
