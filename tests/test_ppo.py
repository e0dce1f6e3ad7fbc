"""PPO (docs/method.md section 6) against independent references: GAE as an explicit forward sum,
the losses in numpy, KL early stopping in both update modes, per-group learning rates,
whole runs (jit, vmap over seeds, determinism), config validation, and a small learning
test (two robots swap places)."""

from __future__ import annotations

import dataclasses
import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rvojax import CircleScenario, ConfigError, EnvParams, NavigationEnv, Observation
from rvojax.networks import ActorCritic, NetworkConfig, init_params, param_labels
from rvojax.ppo import (
    UPDATE_RULES,
    Batch,
    JointUpdate,
    PaperUpdate,
    PPOConfig,
    Transition,
    compute_gae,
    init_runner,
    init_train_state,
    learning_rate_factor,
    make_batch,
    make_iteration,
    make_train,
    ppo_losses,
    update,
    update_rule,
)

KAPPA = 2
TINY = NetworkConfig(gru_hidden=8, actor_hidden=(16,), critic_hidden=(16,))
NETWORK = ActorCritic(TINY)

# These programs run for milliseconds: compile them without LLVM's optimisation passes
# (the same XLA graph, about half the compile time). The learning test trains with the
# default: its run is long enough for the optimised code to pay.
quick_jit = functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 0})


# Programs rebuilt from scratch (determinism, resume) are compiled once per module.
pytestmark = pytest.mark.usefixtures("persistent_compilation_cache")


# ------------------------------------------------------------------ GAE


def reference_gae(reward, value, terminated, truncated, final_value, last_value, gamma, lam):
    """GAE as the explicit forward sum ``A_t = sum_k (gamma lam)^k delta_{t+k}`` up to
    the first cut (termination or truncation), one agent column at a time."""
    reward, value = np.asarray(reward, np.float64), np.asarray(value, np.float64)
    T = reward.shape[0]
    flat = lambda x: np.asarray(x).reshape(T, -1) if np.ndim(x) > 1 else np.asarray(x)[:, None]
    r, v, term, trunc, fin = map(flat, (reward, value, terminated, truncated, final_value))
    last = np.asarray(last_value, np.float64).reshape(-1)
    adv = np.zeros_like(r)
    for j in range(r.shape[1]):
        for t in range(T):
            total, coef = 0.0, 1.0
            for k in range(t, T):
                if term[k, j]:
                    next_value = 0.0
                elif trunc[k, j]:
                    next_value = fin[k, j]
                elif k == T - 1:
                    next_value = last[j]
                else:
                    next_value = v[k + 1, j]
                total += coef * (r[k, j] + gamma * next_value - v[k, j])
                if term[k, j] or trunc[k, j]:
                    break
                coef *= gamma * lam
            adv[t, j] = total
    return adv.reshape(reward.shape), (adv + v).reshape(reward.shape)


def _gae_data(seed, shape=(16, 3, 2)):
    rng = np.random.default_rng(seed)
    u = rng.random(shape)
    terminated = u < 0.15
    truncated = (u >= 0.15) & (u < 0.3)  # the environment never sets both
    data = dict(
        reward=rng.normal(size=shape),
        value=rng.normal(size=shape),
        terminated=terminated,
        truncated=truncated,
        final_value=rng.normal(size=shape) * 3.0,
        last_value=rng.normal(size=shape[1:]),
    )
    return {k: np.asarray(v, np.float32) if v.dtype != bool else v for k, v in data.items()}


@pytest.mark.parametrize(("gamma", "lam"), [(0.99, 0.97), (0.9, 0.5), (1.0, 1.0), (0.99, 0.0)])
def test_gae_matches_forward_sum(gamma, lam):
    data = _gae_data(0)
    assert data["terminated"].any() and data["truncated"].any()
    adv, ret = compute_gae(
        **{k: jnp.asarray(v) for k, v in data.items()}, gamma=gamma, gae_lambda=lam
    )
    want_adv, want_ret = reference_gae(**data, gamma=gamma, lam=lam)
    np.testing.assert_allclose(np.asarray(adv), want_adv, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(ret), want_ret, rtol=1e-5, atol=1e-5)


def test_gae_by_hand():
    """One agent, gamma = lambda = 1: advantages are returns-to-go minus the value, with
    the bootstrap each kind of episode end calls for."""
    reward = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0], np.float32)[:, None]
    value = np.array([0.5, 0.1, 0.2, 0.3, 0.4, 0.6], np.float32)[:, None]
    terminated = np.array([0, 1, 0, 0, 0, 0], bool)[:, None]  # episode 1 ends at t = 1
    truncated = np.array([0, 0, 0, 1, 0, 0], bool)[:, None]  # episode 2 cut at t = 3
    final_value = np.full((6, 1), 10.0, np.float32)
    last_value = np.array([100.0], np.float32)
    adv, ret = compute_gae(
        reward, value, terminated, truncated, final_value, last_value, gamma=1.0, gae_lambda=1.0
    )
    want_ret = [1 + 2, 2, 3 + 4 + 10, 4 + 10, 5 + 6 + 100, 6 + 100]
    np.testing.assert_allclose(np.asarray(ret)[:, 0], want_ret, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(adv)[:, 0], np.array(want_ret) - value[:, 0], rtol=1e-6)
    # lambda = 0: one-step TD errors, final_value only at the truncated step.
    adv0, _ = compute_gae(
        reward, value, terminated, truncated, final_value, last_value, gamma=0.5, gae_lambda=0.0
    )
    next_value = np.array([0.1, 0.0, 0.3, 10.0, 0.6, 100.0])
    np.testing.assert_allclose(
        np.asarray(adv0)[:, 0], reward[:, 0] + 0.5 * next_value - value[:, 0], rtol=1e-6
    )


# ------------------------------------------------------------------ batches and losses


def _observation(rng, shape):
    count = rng.integers(0, KAPPA + 1, size=shape)
    mask = np.arange(KAPPA) >= KAPPA - count[..., None]
    neighbours = rng.normal(size=(*shape, KAPPA, 8)) * mask[..., None]
    return Observation(
        jnp.asarray(rng.normal(size=(*shape, 6)), jnp.float32),
        jnp.asarray(neighbours, jnp.float32),
        jnp.asarray(mask),
    )


@pytest.fixture(scope="module")
def learner():
    params = quick_jit(init_params, static_argnums=(0, 2))(TINY, jax.random.key(0), KAPPA)
    apply = quick_jit(NETWORK.apply)
    return params, apply


def _batch(rng, params, apply, size=64, logp_offset=0.0, noise=0.3):
    """Actions drawn around the current policy; behaviour log-probs = current ones plus
    noise (so ratios spread around 1 and some are clipped) plus ``logp_offset``."""
    obs = _observation(rng, (size,))
    mean, log_std, value = apply(params, obs)
    mean, log_std = np.asarray(mean), np.asarray(log_std)
    action = mean + np.exp(log_std) * rng.normal(size=mean.shape)
    logp = _np_log_prob(action, mean, log_std)
    return Batch(
        obs=obs,
        action=jnp.asarray(action, jnp.float32),
        log_prob=jnp.asarray(logp + noise * rng.normal(size=size) + logp_offset, jnp.float32),
        advantage=jnp.asarray(rng.normal(size=size) * 2.0 + 0.5, jnp.float32),
        target=jnp.asarray(np.asarray(value) + rng.normal(size=size), jnp.float32),
        weight=jnp.asarray(rng.random(size) < 0.7, jnp.float32),
    )


def _np_log_prob(action, mean, log_std):
    sigma = np.exp(log_std)
    return np.sum(
        -((action - mean) ** 2) / (2 * sigma**2) - np.log(sigma) - 0.5 * np.log(2 * np.pi), -1
    )


def reference_losses(params, apply, batch, config):
    mean, log_std, value = (np.asarray(x, np.float64) for x in apply(params, batch.obs))
    action, old = np.asarray(batch.action, np.float64), np.asarray(batch.log_prob, np.float64)
    w = np.asarray(batch.weight, np.float64)
    adv = np.asarray(batch.advantage, np.float64)
    logp = _np_log_prob(action, mean, log_std)
    ratio = np.exp(logp - old)
    if config.normalize_advantages:
        mu = np.sum(w * adv) / w.sum()
        adv = (adv - mu) / (np.sqrt(np.sum(w * (adv - mu) ** 2) / w.sum()) + 1e-8)
    eps = config.clip_eps
    surrogate = np.minimum(ratio * adv, np.clip(ratio, 1 - eps, 1 + eps) * adv)
    wmean = lambda x: np.sum(w * x) / w.sum()
    return {
        "policy_loss": -wmean(surrogate),
        "value_loss": 0.5 * wmean((value - np.asarray(batch.target)) ** 2),
        "entropy": np.sum(log_std + 0.5 * np.log(2 * np.pi * np.e)),
        "approx_kl": wmean((ratio - 1) - np.log(ratio)),
        "clip_fraction": wmean(np.abs(ratio - 1) > eps),
    }


@pytest.fixture(scope="module")
def losses_fns():
    configs = {norm: PPOConfig(normalize_advantages=norm, clip_eps=0.15) for norm in (True, False)}
    return {
        norm: quick_jit(lambda p, b, c=c: ppo_losses(NETWORK, p, b, c))
        for norm, c in configs.items()
    }, configs


@pytest.mark.parametrize("normalize", [True, False])
def test_losses_match_numpy(learner, losses_fns, normalize):
    params, apply = learner
    fns, configs = losses_fns
    batch = _batch(np.random.default_rng(1), params, apply)
    got = fns[normalize](params, batch)
    want = reference_losses(params, apply, batch, configs[normalize])
    assert 0.05 < want["clip_fraction"] < 0.95  # both branches of the clip are exercised
    for name, value in want.items():
        assert float(got[name]) == pytest.approx(value, rel=1e-4, abs=1e-6), name


def test_normalisation_changes_the_policy_loss_only(learner, losses_fns):
    params, apply = learner
    fns, _ = losses_fns
    batch = _batch(np.random.default_rng(2), params, apply)
    a, b = fns[True](params, batch), fns[False](params, batch)
    assert abs(float(a["policy_loss"]) - float(b["policy_loss"])) > 1e-3
    for name in ("value_loss", "entropy", "approx_kl", "clip_fraction"):
        assert float(a[name]) == pytest.approx(float(b[name]), rel=1e-6)


@pytest.mark.parametrize("normalize", [True, False])
def test_masked_samples_do_not_count(learner, losses_fns, normalize):
    """Weight-0 samples filled with garbage change no loss; the losses equal those of
    the real samples alone."""
    params, apply = learner
    fns, _ = losses_fns
    rng = np.random.default_rng(3)
    batch = _batch(rng, params, apply)
    dead = np.asarray(batch.weight) == 0
    assert dead.any() and (~dead).any()

    def spoil(x, scale):
        x = np.asarray(x).copy()
        x[dead] = scale * rng.normal(size=x[dead].shape)
        return jnp.asarray(x, jnp.float32)

    garbage = batch.replace(
        obs=batch.obs.replace(proprio=spoil(batch.obs.proprio, 100.0)),
        action=spoil(batch.action, 50.0),
        log_prob=spoil(batch.log_prob, 30.0),
        advantage=spoil(batch.advantage, 1e4),
        target=spoil(batch.target, 1e4),
    )
    real = jax.tree.map(lambda x: x[~dead], batch)
    fn = fns[normalize]
    clean, dirty, alone = fn(params, batch), fn(params, garbage), fn(params, real)
    for name in clean:
        assert float(dirty[name]) == pytest.approx(float(clean[name]), rel=1e-5, abs=1e-7), name
        assert float(alone[name]) == pytest.approx(float(clean[name]), rel=1e-5, abs=1e-7), name
    # No real sample at all: finite zeros, not NaN.
    empty = fns[normalize](params, batch.replace(weight=jnp.zeros_like(batch.weight)))
    for name in ("policy_loss", "value_loss", "approx_kl", "clip_fraction"):
        assert float(empty[name]) == 0.0


def test_kl_estimator(learner, losses_fns):
    params, apply = learner
    fns, _ = losses_fns
    rng = np.random.default_rng(4)
    on_policy = _batch(rng, params, apply, noise=0.0)
    got = fns[True](params, on_policy)
    assert abs(float(got["approx_kl"])) < 1e-6 and float(got["clip_fraction"]) == 0.0
    # Every sample with the same log-ratio -0.5: KL = (e^-0.5 - 1) + 0.5, never negative.
    shifted = _batch(rng, params, apply, noise=0.0, logp_offset=0.5)
    assert float(fns[True](params, shifted)["approx_kl"]) == pytest.approx(
        np.exp(-0.5) - 1.0 + 0.5, rel=1e-4
    )
    assert float(fns[True](params, _batch(rng, params, apply, noise=2.0))["approx_kl"]) > 0


def test_make_batch_bootstraps_and_flattens(learner):
    """make_batch's GAE on a synthetic (T, B, N) rollout against the forward-sum
    reference, with the network's values of the final and last observations."""
    params, apply = learner
    rng = np.random.default_rng(5)
    T, B, N = 6, 2, 3
    data = _gae_data(6, (T, B, N))
    obs, final_obs, last_obs = (_observation(rng, s) for s in ((T, B, N), (T, B, N), (B, N)))
    acting = rng.random((T, B, N)) < 0.8
    collided = data["terminated"] & (rng.random((T, B, N)) < 0.5)  # some terminations
    transitions = Transition(
        obs=obs,
        action=jnp.asarray(rng.normal(size=(T, B, N, 2)), jnp.float32),
        log_prob=jnp.asarray(rng.normal(size=(T, B, N)), jnp.float32),
        value=jnp.asarray(data["value"]),
        reward=jnp.asarray(data["reward"]),
        terminated=jnp.asarray(data["terminated"]),
        truncated=jnp.asarray(data["truncated"]),
        collided=jnp.asarray(collided),
        acting=jnp.asarray(acting),
        final_obs=final_obs,
    )
    final_value = np.asarray(apply(params, final_obs)[2])
    last_value = np.asarray(apply(params, last_obs)[2])
    assert collided.any() and (data["terminated"] & ~collided).any()
    for bootstrap, at_collision in itertools.product((True, False), (False, True)):
        config = PPOConfig(
            bootstrap_truncation=bootstrap,
            collision_bootstrap=at_collision,
            gamma=0.95,
            gae_lambda=0.9,
        )
        batch = quick_jit(lambda p, t, o, c=config: make_batch(NETWORK, p, t, o, c))(
            params, transitions, last_obs
        )
        if bootstrap:
            ends, cuts, finals = data["terminated"], data["truncated"], final_value
        else:  # the authors' loop: a truncated step ends the return like a terminal one
            ends = data["terminated"] | data["truncated"]
            cuts, finals = np.zeros_like(data["truncated"]), np.zeros_like(final_value)
        if at_collision:  # a collision: cut, and bootstrapped from the robot's own value
            ends, cuts = ends & ~collided, cuts | collided
            finals = np.where(collided, data["value"], finals)
        want_adv, want_ret = reference_gae(
            data["reward"], data["value"], ends, cuts, finals, last_value, 0.95, 0.9
        )
        np.testing.assert_allclose(
            np.asarray(batch.advantage), want_adv.reshape(-1), rtol=1e-4, atol=1e-5
        )
        np.testing.assert_allclose(
            np.asarray(batch.target), want_ret.reshape(-1), rtol=1e-4, atol=1e-5
        )
        # Flattening copies values without arithmetic: exact.
        np.testing.assert_array_equal(
            np.asarray(batch.weight), acting.reshape(-1).astype(np.float32)
        )
        np.testing.assert_array_equal(
            np.asarray(batch.obs.neighbours),
            np.asarray(obs.neighbours).reshape(T * B * N, KAPPA, 8),
        )
        np.testing.assert_array_equal(
            np.asarray(batch.action), np.asarray(transitions.action).reshape(-1, 2)
        )
    assert data["truncated"].any()


# ------------------------------------------------------------------ updates


def _jit_update(config, params):
    del params  # the update rule's optimisers need no parameters
    rule = update_rule(NETWORK, config)
    return quick_jit(lambda ts, b, k: update(rule, ts, b, k))


def _leaves_by_group(params):
    groups = {"encoder": [], "actor": [], "critic": []}
    for leaf, label in zip(
        jax.tree.leaves(params), jax.tree.leaves(param_labels(params)), strict=True
    ):
        groups[label].append(np.asarray(leaf))
    return groups


def _changed(before, after):
    """Per parameter group: did every leaf stay bitwise equal (False) or did some move."""
    a, b = _leaves_by_group(before), _leaves_by_group(after)
    return {g: any(not np.array_equal(x, y) for x, y in zip(a[g], b[g], strict=True)) for g in a}


# float32 puts a floor of about 1e-8 under the KL estimate of an on-policy batch, so
# "tiny" KL targets sit well above it and well below the KL of one optimiser step.
TINY_KL = 1e-6


def test_joint_update_kl_early_stop(learner):
    params, apply = learner
    batch = _batch(np.random.default_rng(7), params, apply, size=64, noise=0.0)
    config = PPOConfig(
        epochs=3, minibatches=2, actor_lr=1e-2, encoder_lr=1e-2, critic_lr=1e-2, target_kl=TINY_KL
    )
    state = init_train_state(config, params)
    new_state, metrics = _jit_update(config, params)(state, batch, jax.random.key(1))
    # The first epoch runs (its first minibatch is on-policy), then its KL stops the rest.
    assert int(metrics["update_epochs"]) == 1
    assert float(metrics["approx_kl"]) > 1.5 * TINY_KL
    assert int(new_state.iteration) == 1
    assert all(_changed(params, new_state.params).values())


def test_joint_update_learning_rates_per_group(learner):
    """actor_lr = encoder_lr = 0: only the critic head moves; every epoch runs without
    a KL target."""
    params, apply = learner
    batch = _batch(np.random.default_rng(8), params, apply, size=64)
    config = PPOConfig(
        epochs=2, minibatches=4, actor_lr=0.0, encoder_lr=0.0, critic_lr=1e-2, target_kl=None
    )
    state = init_train_state(config, params)
    new_state, metrics = _jit_update(config, params)(state, batch, jax.random.key(2))
    assert int(metrics["update_epochs"]) == 2
    assert _changed(params, new_state.params) == {"encoder": False, "actor": False, "critic": True}
    assert float(metrics["value_loss"]) > 0 and np.isfinite(float(metrics["policy_loss"]))


def test_skipping_idle_minibatches_changes_nothing_when_every_sample_acts(learner):
    params, apply = learner
    batch = _batch(np.random.default_rng(10), params, apply, size=64)
    batch = batch.replace(weight=jnp.ones_like(batch.weight))
    results = []
    for skip in (False, True):
        config = PPOConfig(epochs=2, minibatches=4, target_kl=None, skip_idle_minibatches=skip)
        state = init_train_state(config, params)
        results.append(_jit_update(config, params)(state, batch, jax.random.key(3))[0].params)
    # Two differently compiled programs: equal up to float reassociation (XLA may fuse
    # the two variants differently on another CPU), not bit for bit.
    for a, b in zip(jax.tree.leaves(results[0]), jax.tree.leaves(results[1]), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-7)


def test_skipping_idle_minibatches_steps_on_the_acting_samples_only(learner):
    """10 acting samples among 64 in minibatches of 16: with skipping, each epoch is one
    optimiser step on those 10 samples (the reference: the same samples padded to one
    minibatch of 16); without, each epoch takes four steps, three on idle minibatches."""
    params, apply = learner
    rng = np.random.default_rng(11)
    batch = _batch(rng, params, apply, size=64)
    acting = np.zeros(64, bool)
    acting[rng.choice(64, 10, replace=False)] = True
    batch = batch.replace(weight=jnp.asarray(acting, jnp.float32))
    kept = np.concatenate([np.flatnonzero(acting), np.flatnonzero(~acting)[:6]])
    reference_batch = jax.tree.map(lambda x: x[kept], batch)

    def run(batch, minibatches, skip):
        # Two epochs: Adam's step count must not advance on the skipped minibatches of
        # the first. With 4 minibatches these are the previous test's two programs (the
        # persistent cache compiles each once).
        config = PPOConfig(
            epochs=2, minibatches=minibatches, target_kl=None, skip_idle_minibatches=skip
        )
        state = init_train_state(config, params)
        return _jit_update(config, params)(state, batch, jax.random.key(4))[0].params

    skipped = run(batch, 4, True)
    reference = run(reference_batch, 1, False)
    for a, b in zip(jax.tree.leaves(skipped), jax.tree.leaves(reference), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-7)
    not_skipped = run(batch, 4, False)
    assert any(
        not np.allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-6)
        for a, b in zip(jax.tree.leaves(not_skipped), jax.tree.leaves(reference), strict=True)
    )


def test_learning_rate_factor_by_hand():
    config = PPOConfig(anneal_lr=True, total_iterations=10)
    for iteration, expected in [(0, 1.0), (5, 0.55), (10, 0.1), (25, 0.1)]:
        assert float(learning_rate_factor(config, jnp.asarray(iteration))) == pytest.approx(
            expected
        )
    assert float(learning_rate_factor(PPOConfig(anneal_lr=False), jnp.asarray(7))) == 1.0


@pytest.mark.parametrize("mode", ["joint", "paper"])
def test_learning_rate_anneals_by_iteration_not_optimiser_step(learner, mode):
    """A fresh optimiser (Adam step 0) at PPO iteration 5 of 10 steps with 55 % of the
    rate. Adam's first step is ``-lr * g / (|g| + eps)``, so the parameter change is
    exactly the unannealed one times 0.55. (A schedule on Adam's own step count, which
    skipped minibatches and KL-stopped epochs leave behind, would give 1.) The unannealed
    step is the same program's at iteration 0, where the factor is exactly 1
    (test_learning_rate_factor_by_hand): one compile serves both."""
    params, apply = learner
    batch = _batch(np.random.default_rng(12), params, apply, size=32)
    config = PPOConfig(
        update_mode=mode,
        epochs=1,
        minibatches=1,
        policy_iterations=1,
        value_iterations=1,
        target_kl=None,
        anneal_lr=True,
        total_iterations=10,
        # Paper mode: the value phase would step the shared encoder again from
        # parameters the first phase moved differently; freeze it to keep one step.
        critic_lr=0.0 if mode == "paper" else 1e-3,
    )
    run = _jit_update(config, params)
    steps = {}
    for iteration in (0, 5):
        state = init_train_state(config, params).replace(
            iteration=jnp.asarray(iteration, jnp.int32)
        )
        new = run(state, batch, jax.random.key(5))[0].params
        steps[iteration] = [
            np.asarray(b) - np.asarray(a)
            for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(new), strict=True)
        ]
    moved = 0
    for plain, annealed in zip(steps[0], steps[5], strict=True):
        # atol: float32 rounding of parameters near 1 (the step itself is ~1e-3).
        np.testing.assert_allclose(annealed, 0.55 * plain, rtol=1e-3, atol=2e-7)
        moved += int(np.any(plain != 0))
    assert moved > 0


def test_paper_update_policy_iterations_and_kl_stop(learner):
    params, apply = learner
    rng = np.random.default_rng(9)
    config = PPOConfig.paper(
        value_iterations=2, policy_iterations=3, actor_lr=1e-3, critic_lr=1e-3, target_kl=TINY_KL
    )
    run = _jit_update(config, params)
    fresh = init_train_state(config, params)
    assert len(fresh.opt_states) == 2  # one Adam per phase
    on_policy = _batch(rng, params, apply, noise=0.0)
    # Zero advantages: zero policy gradient, the KL stays at 0 and all 3 steps run.
    flat, m3 = run(fresh, on_policy.replace(advantage=jnp.zeros(64)), jax.random.key(0))
    assert int(m3["update_epochs"]) == 3
    assert not _changed(params, flat.params)["actor"]
    # On-policy, the first step is taken (KL 0), the second sees the moved policy and stops.
    stepped, m1 = run(fresh, on_policy, jax.random.key(0))
    assert int(m1["update_epochs"]) == 1
    assert float(m1["approx_kl"]) > 1.5 * TINY_KL
    assert all(_changed(params, stepped.params).values())
    # Already off-policy (every ratio e^1): no policy step; the value phase still runs.
    off = _batch(rng, params, apply, noise=0.0, logp_offset=-1.0)
    held, m0 = run(fresh, off, jax.random.key(0))
    assert int(m0["update_epochs"]) == 0
    assert float(m0["approx_kl"]) == pytest.approx(np.e - 2.0, rel=1e-4)
    assert _changed(params, held.params) == {"encoder": True, "actor": False, "critic": True}
    # The actor Adam never stepped: its state is untouched (passed through, exact); the
    # critic's did.
    for a, b in zip(
        jax.tree.leaves(held.opt_states[0]), jax.tree.leaves(fresh.opt_states[0]), strict=True
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert any(
        not np.array_equal(np.asarray(a), np.asarray(b))
        for a, b in zip(
            jax.tree.leaves(held.opt_states[1]), jax.tree.leaves(fresh.opt_states[1]), strict=True
        )
    )


# ------------------------------------------------------------------ whole runs


RUN_ENV = NavigationEnv(CircleScenario(num_robots=2, radius=2.0, random_rotation=True), kappa=KAPPA)
RUN_PPO = PPOConfig(num_envs=3, rollout_steps=8, epochs=1, minibatches=2)
RUN_ITERATIONS = 3


def _run(keys):
    train = quick_jit(
        jax.vmap(make_train(RUN_ENV, EnvParams.train(), TINY, RUN_PPO, RUN_ITERATIONS))
    )
    out = train(keys)
    return train, jax.device_get(out)


@pytest.fixture(scope="module")
def runs():
    keys = jnp.stack([jax.random.key(0), jax.random.key(1), jax.random.key(0)])
    return keys, *_run(keys)


def test_make_train_vmaps_seeds_in_one_compile(runs):
    keys, train, (runner, metrics) = runs
    assert train._cache_size() == 1
    assert metrics["successes"].shape == (3, RUN_ITERATIONS)
    np.testing.assert_array_equal(runner.train_state.iteration, RUN_ITERATIONS)
    steps = RUN_ITERATIONS * RUN_PPO.rollout_steps * RUN_PPO.num_envs
    np.testing.assert_array_equal(runner.env_steps, steps)
    assert np.all(metrics["samples"] <= RUN_PPO.rollout_steps * RUN_PPO.num_envs * 2)
    assert np.all(metrics["samples"] > 0)
    for name in ("policy_loss", "value_loss", "entropy", "approx_kl", "mean_reward"):
        assert np.all(np.isfinite(metrics[name])), name
    # Seeds 0 and 1 are different runs...
    leaves = [np.asarray(x) for x in jax.tree.leaves(runner.train_state.params)]
    assert any(not np.array_equal(x[0], x[1]) for x in leaves)
    assert not np.array_equal(metrics["mean_reward"][0], metrics["mean_reward"][1])
    # ...and the two copies of seed 0 are the same run, bit for bit.
    for x in jax.tree.leaves((runner, metrics)):
        x = np.asarray(
            jax.random.key_data(x) if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else x
        )
        np.testing.assert_array_equal(x[0], x[2])
    # ema_decay 0 (RUN_PPO's default): the moving average is the learner itself.
    assert RUN_PPO.ema_decay == 0.0
    average = [np.asarray(x) for x in jax.tree.leaves(runner.train_state.ema_params)]
    for got, want in zip(average, leaves, strict=True):
        np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7)
    # Training changed the parameters.
    init = quick_jit(init_params, static_argnums=(0, 2))(TINY, jax.random.split(keys[0])[0], KAPPA)
    assert any(
        not np.array_equal(np.asarray(a), b[0])
        for a, b in zip(jax.tree.leaves(init), leaves, strict=True)
    )


def test_make_train_is_deterministic(runs):
    """Rebuilding the whole run from scratch (fresh trace) reproduces it exactly."""
    keys, _, first = runs
    _, second = _run(keys)
    for a, b in zip(jax.tree.leaves(first), jax.tree.leaves(second), strict=True):
        if jnp.issubdtype(a.dtype, jax.dtypes.prng_key):
            a, b = jax.random.key_data(a), jax.random.key_data(b)
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_parameter_average_follows_the_learner():
    """Over two iterations the moving average is ``decay * average + (1 - decay) *
    params`` by hand, starting from the initial parameters. (Decay 0, where the average
    is the learner, is RUN_PPO's own setting: checked on the whole runs above.)"""
    decay = 0.75
    config = dataclasses.replace(RUN_PPO, ema_decay=decay)
    iteration = quick_jit(make_iteration(RUN_ENV, EnvParams.train(), TINY, config))
    params = quick_jit(init_params, static_argnums=(0, 2))(TINY, jax.random.key(3), KAPPA)
    fresh = quick_jit(
        lambda p, k: init_runner(RUN_ENV, EnvParams.train(), config, init_train_state(config, p), k)
    )
    runner = fresh(params, jax.random.key(4))
    expected = [np.asarray(x, np.float64) for x in jax.tree.leaves(params)]
    for _ in range(2):
        runner, _ = iteration(runner)
        learner = [np.asarray(x, np.float64) for x in jax.tree.leaves(runner.train_state.params)]
        expected = [decay * e + (1 - decay) * p for e, p in zip(expected, learner, strict=True)]
        average = jax.tree.leaves(runner.train_state.ema_params)
        for got, want in zip(average, expected, strict=True):
            np.testing.assert_allclose(np.asarray(got), want, rtol=1e-6, atol=1e-7)
    assert any(not np.array_equal(a, b) for a, b in zip(expected, learner, strict=True))


# ------------------------------------------------------------------ validation


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("num_envs", 0),
        ("rollout_steps", 2.5),
        ("epochs", 0),
        ("minibatches", -1),
        ("policy_iterations", 0),
        ("value_iterations", 0),
        ("total_iterations", 0),
        ("gamma", 1.5),
        ("gae_lambda", -0.1),
        ("clip_eps", 0.0),
        ("update_mode", "adam"),
        ("actor_lr", -1e-3),
        ("critic_lr", 2.0),
        ("encoder_lr", float("nan")),
        ("value_coef", -1.0),
        ("entropy_coef", -0.1),
        ("max_grad_norm", 0.0),
        ("target_kl", 0.0),
        ("reward_scale", 0.0),
        ("reward_scale", float("inf")),
        ("ema_decay", 1.0),
        ("ema_decay", -0.1),
    ],
)
def test_ppo_config_validation(field, value):
    with pytest.raises(ConfigError, match=field):
        PPOConfig(**{field: value})


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("value_coef", 1e4),
        ("entropy_coef", 1e4),
        ("reward_scale", 1e4),
        ("max_grad_norm", 1e7),
        ("target_kl", 1e4),
    ],
)
def test_ppo_config_upper_bounds(field, value):
    with pytest.raises(ConfigError, match=rf"PPOConfig\.{field} = .*allowed range"):
        PPOConfig(**{field: value})


def test_update_rule_is_chosen_once_by_config():
    """Each update mode is its own class with its own optimisers, built at construction;
    the optimiser state layout matches :func:`init_train_state`'s."""
    # Structure only: abstract parameters and states, nothing compiled.
    params = jax.eval_shape(lambda: init_params(TINY, jax.random.key(0), KAPPA))
    for mode, cls, count in (("joint", JointUpdate, 1), ("paper", PaperUpdate, 2)):
        config = PPOConfig(update_mode=mode)
        rule = update_rule(NETWORK, config)
        assert type(rule) is cls and UPDATE_RULES[mode] is cls
        assert rule.optimizers is rule.optimizers and len(rule.optimizers) == count
        states = jax.eval_shape(lambda p, r=rule: tuple(tx.init(p) for tx in r.optimizers), params)
        fresh = jax.eval_shape(lambda p, c=config: init_train_state(c, p).opt_states, params)
        assert jax.tree.structure(states) == jax.tree.structure(fresh)


def test_ppo_config_presets():
    paper = PPOConfig.paper()
    assert (paper.actor_lr, paper.critic_lr, paper.target_kl) == (4e-6, 5e-5, 0.01)
    assert (paper.policy_iterations, paper.value_iterations) == (50, 50)
    assert paper.update_mode == "paper" and not paper.normalize_advantages
    assert not paper.bootstrap_truncation and paper.max_grad_norm is None
    assert paper.gamma == 0.99 and paper.gae_lambda == 0.97 and paper.clip_eps == 0.2
    assert PPOConfig.paper(actor_lr=1e-4).actor_lr == 1e-4
    assert PPOConfig(max_grad_norm=None, target_kl=None).target_kl is None
    assert dataclasses.replace(PPOConfig(), num_envs=8).num_envs == 8


# ------------------------------------------------------------------ learning


@pytest.mark.slow
def test_two_robots_learn_to_swap():
    """Two robots on the training circle (radius 4, antipodal goals) learn to swap places:
    after 100 iterations the deterministic policy succeeds on the paper's evaluation
    protocol (true contact, 300 steps, held-out validation seeds), the untrained one never.

    Two robots on an empty circle see at most one neighbour, so one neighbour slot
    (kappa 1) gives the same policy function as the default 5 (the GRUs skip the padded
    slots) at a fifth of the GRU work per step.

    Measured with this setting (32 envs x 32 steps, lr 2e-3, kappa 1), seeds 0-11:
    validation success 0.88-1.0 (ten of twelve 1.0), collisions <= 0.11, the last ten
    iterations' training success 0.83-1.0; the fixed seed reached 1.0. (Kappa 5, seeds
    0-8: 0.70-1.0.)
    """
    from rvojax.config import StageConfig, TrainConfig, ValidationConfig
    from rvojax.training import make_validator, validation_score

    lr = 2e-3
    config = TrainConfig(
        network=NetworkConfig(gru_hidden=32, actor_hidden=(64, 64), critic_hidden=(64, 64)),
        ppo=PPOConfig(num_envs=32, rollout_steps=32, actor_lr=lr, encoder_lr=lr, critic_lr=lr),
        stages=(StageConfig(num_robots=2, iterations=100),),
        validation=ValidationConfig(episodes=100, robots=(2,)),
        kappa=1,
    )
    stage = config.stages[0]
    env = NavigationEnv(stage.scenario(), config.kappa)
    train = jax.jit(make_train(env, config.env, config.network, config.ppo, stage.iterations))
    runner, metrics = train(jax.random.key(2))
    validate = make_validator(config)
    untrained = quick_jit(init_params, static_argnums=(0, 2))(config.network, jax.random.key(2), 1)
    before = validate(untrained)["2"]
    after = validate(runner.train_state.params)["2"]
    successes = np.asarray(metrics["successes"]) / np.maximum(np.asarray(metrics["episodes"]), 1)
    assert before["success_rate"] == 0.0
    assert after["success_rate"] >= 0.6, (after, successes[-10:])
    assert after["collision_rate"] <= 0.4
    assert validation_score({"2": after}) == after["success_rate"]
    assert successes[-10:].mean() >= 0.5  # most training episodes succeed by the end
