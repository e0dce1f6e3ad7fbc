"""The BiGRU actor-critic of RL-RVO (paper section IV-B, docs/method.md section 5), in Flax linen.

The neighbour sequence (``K`` 8-vectors, most dangerous last) runs through a forward and a
backward GRU that skip masked slots, so padding never changes the result; the two final
hidden states are summed, concatenated with the 6 proprioceptive values and layer-
normalised. An MLP head gives the tanh-squashed action mean (state-independent log-std)
and another the value. Parameters are a plain nested dict (``params["params"]...``), the
format the export tools read.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from rvojax.observation import NEIGHBOUR_DIM, PROPRIO_DIM, Observation
from rvojax.validation import ConfigError, check_choice, check_range

Array = jax.Array

# Upper bounds of the architecture: far above any useful size for this task (the paper's
# is 256), low enough that a typo cannot ask for gigabytes of parameters.
MAX_WIDTH = 4096
MAX_LAYERS = 16

ACTIVATIONS = {"relu": nn.relu, "tanh": jnp.tanh, "elu": nn.elu, "gelu": nn.gelu}


@dataclasses.dataclass(frozen=True)
class NetworkConfig:
    """Architecture of the actor-critic.

    Attributes:
      gru_hidden: hidden size of each GRU direction (paper: 256).
      actor_hidden: hidden layer widths of the actor MLP (paper: 256, 256).
      critic_hidden: hidden layer widths of the critic MLP (paper: 256, 256).
      shared_encoder: one BiGRU + LayerNorm feeding both heads (the authors' code) or
        one per head.
      activation: hidden activation of the MLPs (``relu``, ``tanh``, ``elu``, ``gelu``).
      log_std_init: initial state-independent log standard deviation (paper: -1).
    """

    gru_hidden: int = 256
    actor_hidden: tuple[int, ...] = (256, 256)
    critic_hidden: tuple[int, ...] = (256, 256)
    shared_encoder: bool = True
    activation: str = "relu"
    log_std_init: float = -1.0

    def __post_init__(self) -> None:
        o = "NetworkConfig"
        check_range(o, "gru_hidden", self.gru_hidden, 1, MAX_WIDTH, integer=True)
        for name in ("actor_hidden", "critic_hidden"):
            widths = getattr(self, name)
            if not isinstance(widths, Sequence) or not all(
                isinstance(w, (int, np.integer)) and not isinstance(w, bool) for w in widths
            ):
                raise ConfigError(f"{o}.{name} must be a tuple of positive ints")
            if len(widths) > MAX_LAYERS:
                raise ConfigError(
                    f"{o}.{name} has {len(widths)} layers; at most {MAX_LAYERS} are allowed"
                )
            for index, width in enumerate(widths):
                check_range(o, f"{name}[{index}]", width, 1, MAX_WIDTH, integer=True)
            object.__setattr__(self, name, tuple(int(w) for w in widths))
        check_choice("NetworkConfig", "activation", self.activation, tuple(ACTIVATIONS))
        check_range("NetworkConfig", "log_std_init", self.log_std_init, -20.0, 2.0)

    @classmethod
    def paper(cls) -> NetworkConfig:
        """The authors' sizes: BiGRU 256, MLPs 256-256, shared encoder (~676k params)."""
        return cls()


class MaskedGRU(nn.Module):
    """A GRU over a short sequence that leaves the state unchanged on masked steps.

    PyTorch's GRU equations (``n = tanh(W_in x + b_in + r * (W_hn h + b_hn))``), with the
    three gates fused into one input and one recurrent matmul per step.
    """

    hidden: int
    reverse: bool = False

    @nn.compact
    def __call__(self, inputs: Array, mask: Array) -> Array:
        """``inputs (..., K, F)``, ``mask (..., K)`` -> final hidden state ``(..., H)``."""
        h_dim = self.hidden
        scale = 1.0 / jnp.sqrt(h_dim)
        init = nn.initializers.uniform(2 * scale)

        def shifted(key, shape, dtype=jnp.float32):  # U(-1/sqrt(H), 1/sqrt(H)) like PyTorch
            return init(key, shape, dtype) - scale

        w_input = self.param("w_input", shifted, (inputs.shape[-1], 3 * h_dim))
        b_input = self.param("b_input", shifted, (3 * h_dim,))
        w_hidden = self.param("w_hidden", shifted, (h_dim, 3 * h_dim))
        b_hidden = self.param("b_hidden", shifted, (3 * h_dim,))

        projected = inputs @ w_input + b_input  # all K input projections in one matmul
        h = jnp.zeros((*inputs.shape[:-2], h_dim), inputs.dtype)
        steps = list(range(inputs.shape[-2]))
        for i, k in enumerate(reversed(steps) if self.reverse else steps):
            x = projected[..., k, :]
            # The state starts at zero, so the first recurrent matmul is just the bias.
            g = b_hidden if i == 0 else h @ w_hidden + b_hidden
            r = nn.sigmoid(x[..., :h_dim] + g[..., :h_dim])
            z = nn.sigmoid(x[..., h_dim : 2 * h_dim] + g[..., h_dim : 2 * h_dim])
            n = jnp.tanh(x[..., 2 * h_dim :] + r * g[..., 2 * h_dim :])
            new_h = (1.0 - z) * n + z * h
            h = jnp.where(mask[..., k, None], new_h, h)
        return h


class Encoder(nn.Module):
    """BiGRU over the neighbours, summed final states, concatenated with proprio, LayerNorm.

    Output ``(..., gru_hidden + 6)``.
    """

    gru_hidden: int

    @nn.compact
    def __call__(self, obs: Observation) -> Array:
        forward = MaskedGRU(self.gru_hidden, name="forward_gru")(obs.neighbours, obs.neighbour_mask)
        backward = MaskedGRU(self.gru_hidden, reverse=True, name="backward_gru")(
            obs.neighbours, obs.neighbour_mask
        )
        features = jnp.concatenate([forward + backward, obs.proprio], axis=-1)
        return nn.LayerNorm(name="layer_norm")(features)


def orthogonal(scale: float = 1.0) -> nn.initializers.Initializer:
    """Flax's orthogonal kernel initializer, unbatched under ``vmap``.

    Values equal ``nn.initializers.orthogonal(scale)``'s for the same key. Under ``vmap``
    (many seeds or learners initialised in one program) the QR decomposition behind it
    runs once per key in a loop instead of as one batched LAPACK call: with jaxlib 0.10 on
    the CPU, two batched QRs in one program can wedge XLA's thread pool and hang the
    process forever (every thread idle, the program never done), and each MLP layer is one
    such QR. The loop costs nothing that matters: initialisation runs once per learner.
    """
    base = nn.initializers.orthogonal(scale)

    def init(key: Array, shape: tuple[int, ...], dtype: Any = jnp.float32) -> Array:
        return jax.custom_batching.sequential_vmap(lambda k: base(k, shape, dtype))(key)

    return init


class MLP(nn.Module):
    hidden: tuple[int, ...]
    out: int
    activation: str = "relu"
    out_scale: float = 1.0

    @nn.compact
    def __call__(self, x: Array) -> Array:
        act = ACTIVATIONS[self.activation]
        for i, width in enumerate(self.hidden):
            x = act(nn.Dense(width, kernel_init=orthogonal(jnp.sqrt(2.0)), name=f"dense_{i}")(x))
        return nn.Dense(self.out, kernel_init=orthogonal(self.out_scale), name="out")(x)


class ActorCritic(nn.Module):
    """``apply(params, obs) -> (action_mean (..., 2), log_std (2,), value (...))``."""

    config: NetworkConfig

    def setup(self) -> None:
        cfg = self.config
        if cfg.shared_encoder:
            self.encoder = Encoder(cfg.gru_hidden)
        else:
            self.actor_encoder = Encoder(cfg.gru_hidden)
            self.critic_encoder = Encoder(cfg.gru_hidden)
        self.actor = MLP(cfg.actor_hidden, 2, cfg.activation, out_scale=0.01)
        self.critic = MLP(cfg.critic_hidden, 1, cfg.activation, out_scale=1.0)
        self.log_std = self.param("log_std", nn.initializers.constant(cfg.log_std_init), (2,))

    def __call__(self, obs: Observation) -> tuple[Array, Array, Array]:
        if self.config.shared_encoder:
            actor_features = critic_features = self.encoder(obs)
        else:
            actor_features = self.actor_encoder(obs)
            critic_features = self.critic_encoder(obs)
        mean = jnp.tanh(self.actor(actor_features))
        value = self.critic(critic_features)[..., 0]
        return mean, self.log_std, value

    def action_mean(self, obs: Observation) -> Array:
        """Deterministic action (evaluation): the tanh-squashed mean, ``(..., 2)``."""
        features = self.encoder(obs) if self.config.shared_encoder else self.actor_encoder(obs)
        return jnp.tanh(self.actor(features))


def dummy_observation(kappa: int, batch: tuple[int, ...] = (1,)) -> Observation:
    """An all-zero observation of the given batch shape, for ``init``."""
    return Observation(
        proprio=jnp.zeros((*batch, PROPRIO_DIM)),
        neighbours=jnp.zeros((*batch, kappa, NEIGHBOUR_DIM)),
        neighbour_mask=jnp.zeros((*batch, kappa), bool),
    )


def init_params(config: NetworkConfig, key: Array, kappa: int) -> dict[str, Any]:
    """Fresh parameters ``{"params": {...}}`` for :class:`ActorCritic`."""
    return ActorCritic(config).init(key, dummy_observation(kappa))


def param_count(params: Any) -> int:
    return sum(int(x.size) for x in jax.tree.leaves(params))


def gaussian_sample(mean: Array, log_std: Array, key: Array) -> Array:
    """``a ~ N(mean, exp(log_std)^2)`` per entry: ``(..., 2)`` (no squashing or clipping;
    the environment bounds the command)."""
    return mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)


def gaussian_log_prob(action: Array, mean: Array, log_std: Array) -> Array:
    """Log density of a diagonal Gaussian, summed over the action axis: ``(..., 2) -> (...)``."""
    z = (action - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z * z - log_std - 0.5 * jnp.log(2.0 * jnp.pi), axis=-1)


def gaussian_entropy(log_std: Array) -> Array:
    """Entropy of the diagonal Gaussian (state-independent), a scalar."""
    return jnp.sum(log_std + 0.5 * jnp.log(2.0 * jnp.pi * jnp.e))


def param_labels(params: Any) -> Any:
    """Label every leaf ``encoder``, ``actor`` or ``critic`` (for per-group optimisers).

    ``log_std`` belongs to the actor; with separate encoders each belongs to its head.
    """

    def label(path: tuple[Any, ...], _: Any) -> str:
        names = [getattr(p, "key", str(p)) for p in path]
        top = names[1] if names and names[0] == "params" and len(names) > 1 else names[0]
        if top in ("actor", "log_std", "actor_encoder"):
            return "actor"
        if top in ("critic", "critic_encoder"):
            return "critic"
        return "encoder"

    return jax.tree_util.tree_map_with_path(label, params)
