"""PPO: GAE and the loss against independent references, the trainer on the toy environment.

GAE and loss tests draw fresh random inputs every run; the seed is printed (pytest shows it on
failure) and is part of every assertion message.
"""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjxnav.config import PPOConfig, TrainConfig
from mjxnav.learn.losses import Batch, compute_gae, explained_variance, ppo_loss
from mjxnav.learn.networks import gaussian_log_prob, make_networks
from mjxnav.learn.ppo import _strong_types, aggregate_env_metrics, make_train
from helpers.np_reference import np_mlp
from helpers.seeds import fresh_rng
from helpers.toy_env import ToyEnv


# ------------------------------------------------------------------------------------- GAE


def gae_loop(r, v, nv, term, done, gamma, lam):
    """Plain Python GAE, one environment and one step at a time."""
    T, B = r.shape
    adv = np.zeros((T, B))
    for b in range(B):
        running = 0.0
        for t in reversed(range(T)):
            bootstrap = 0.0 if term[t, b] else nv[t, b]
            delta = r[t, b] + gamma * bootstrap - v[t, b]
            running = delta + (0.0 if done[t, b] else gamma * lam * running)
            adv[t, b] = running
    return adv, adv + v


def random_episodes(rng, T, B):
    """Rewards, values and end flags with terminations and truncations both present."""
    r = rng.normal(size=(T, B))
    v = rng.normal(size=(T, B))
    done = rng.random((T, B)) < 0.25
    trunc = done & (rng.random((T, B)) < 0.5)
    done[1, 0], trunc[1, 0] = True, True      # a truncation
    done[2, 0], trunc[2, 0] = True, False     # a termination right after
    done[T - 1, 1], trunc[T - 1, 1] = True, False  # a termination on the rollout's last step
    term = done & ~trunc
    # V(final_obs_t) is V(obs_{t+1}) unless the episode ended or the rollout stops at t.
    nv = rng.normal(size=(T, B))
    nv[:-1] = np.where(done[:-1], nv[:-1], v[1:])
    return r, v, nv, term.astype(np.float64), done.astype(np.float64)


def monte_carlo_returns(r, nv, term, done, gamma):
    """Discounted sums to each episode's end, bootstrapped with V(final_obs) unless terminated."""
    T, B = r.shape
    out = np.zeros((T, B))
    for b in range(B):
        for t in range(T):
            g, disc = 0.0, 1.0
            for k in range(t, T):
                g += disc * r[k, b]
                if done[k, b] or k == T - 1:
                    g += disc * gamma * (1.0 - term[k, b]) * nv[k, b]
                    break
                disc *= gamma
            out[t, b] = g
    return out


def test_gae_matches_python_loop():
    rng, seed = fresh_rng()
    T, B = 23, 7
    r, v, nv, term, done = random_episodes(rng, T, B)
    gamma, lam = rng.uniform(0.9, 0.999), rng.uniform(0.5, 1.0)
    adv, ret = compute_gae(*(jnp.asarray(x, jnp.float32) for x in (r, v, nv, term, done)),
                           gamma, lam)
    ref_adv, ref_ret = gae_loop(r, v, nv, term, done, gamma, lam)
    np.testing.assert_allclose(adv, ref_adv, rtol=1e-4, atol=1e-4, err_msg=f"seed {seed}")
    np.testing.assert_allclose(ret, ref_ret, rtol=1e-4, atol=1e-4, err_msg=f"seed {seed}")


def test_gae_lambda_one_is_monte_carlo_and_zero_is_td():
    rng, seed = fresh_rng()
    T, B = 19, 6
    r, v, nv, term, done = random_episodes(rng, T, B)
    gamma = rng.uniform(0.9, 0.999)
    args = [jnp.asarray(x, jnp.float32) for x in (r, v, nv, term, done)]
    adv, ret = compute_gae(*args, gamma, 1.0)
    mc = monte_carlo_returns(r, nv, term, done, gamma)
    np.testing.assert_allclose(ret, mc, rtol=1e-4, atol=1e-4, err_msg=f"seed {seed}")
    np.testing.assert_allclose(adv, mc - v, rtol=1e-4, atol=1e-4, err_msg=f"seed {seed}")
    # A termination does not bootstrap; a truncation does, with V(final_obs).
    assert ret[1, 0] == pytest.approx(r[1, 0] + gamma * nv[1, 0], abs=1e-4)
    assert ret[2, 0] == pytest.approx(r[2, 0], abs=1e-4)
    _, td = compute_gae(*args, gamma, 0.0)
    np.testing.assert_allclose(td, r + gamma * (1 - term) * nv, rtol=1e-4, atol=1e-4,
                               err_msg=f"seed {seed}")


# ------------------------------------------------------------------------------- PPO loss


def np_ppo_loss(params, batch, cfg):
    """The PPO objective in float64 numpy, from the formulas."""
    obs = np.asarray(batch.obs, np.float64)
    mean = np_mlp(params.actor, obs)
    value = np_mlp(params.critic, obs)[:, 0]
    log_std = np.asarray(params.log_std, np.float64)
    a = np.asarray(batch.actions, np.float64)
    logp = np.sum(-0.5 * ((a - mean) / np.exp(log_std)) ** 2 - log_std - 0.5 * np.log(2 * np.pi),
                  axis=1)
    ratio = np.exp(logp - np.asarray(batch.log_probs, np.float64))
    adv = np.asarray(batch.advantages, np.float64)
    if cfg.normalize_advantages:
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    eps = cfg.clip_epsilon
    policy = -np.mean(np.minimum(ratio * adv, np.clip(ratio, 1 - eps, 1 + eps) * adv))
    vloss = 0.5 * np.mean((value - np.asarray(batch.returns, np.float64)) ** 2)
    entropy = np.sum(0.5 * np.log(2 * np.pi * np.e * np.exp(2 * log_std)))
    return {
        "loss": policy + cfg.value_coef * vloss - cfg.entropy_coef * entropy,
        "policy_loss": policy,
        "value_loss": vloss,
        "entropy": entropy,
        "approx_kl": np.mean(ratio - 1 - np.log(ratio)),
        "clip_fraction": np.mean(np.abs(ratio - 1) > eps),
    }


@pytest.mark.parametrize("mode,normalize", [("fixed", True), ("learned", False)])
def test_ppo_loss_matches_numpy(mode, normalize):
    rng, seed = fresh_rng()
    cfg = PPOConfig(action_std=mode, normalize_advantages=normalize, entropy_coef=0.01,
                    value_coef=0.7, hidden_sizes=(16, 16))
    nets = make_networks(5, 2, cfg)
    # Random parameters of the networks' layout (no initializer to compile).
    params = jax.tree.map(lambda x: jnp.asarray(0.5 * rng.standard_normal(x.shape), x.dtype),
                          jax.eval_shape(nets.init, jax.random.PRNGKey(0)))
    M = 64
    obs = jnp.asarray(rng.uniform(-1, 1, (M, 5)), jnp.float32)
    mean, std = nets.policy(params, obs)
    actions = mean + std * jnp.asarray(rng.standard_normal((M, 2)), jnp.float32)
    # Old log-probs spread around the current ones, so that some ratios leave [0.8, 1.2]. No
    # log-ratio lies within 1e-3 of a clip edge: there the clipped objective has a kink that the
    # central difference below could straddle, and float32 and float64 could count the sample
    # on different sides (about 0.1 % of draws otherwise).
    log_ratio = rng.normal(0, 0.3, M)
    for edge in np.log([1 - cfg.clip_epsilon, 1 + cfg.clip_epsilon]):
        near = np.abs(log_ratio - edge) < 1e-3
        log_ratio[near] = edge + np.where(log_ratio[near] < edge, -1e-3, 1e-3)
    old = gaussian_log_prob(mean, std, actions) - jnp.asarray(log_ratio, jnp.float32)
    batch = Batch(obs=obs, actions=actions, log_probs=old,
                  values=jnp.asarray(rng.normal(size=M), jnp.float32),
                  advantages=jnp.asarray(rng.normal(0.5, 2.0, M), jnp.float32),
                  returns=jnp.asarray(rng.normal(size=M), jnp.float32))

    loss, metrics = jax.jit(lambda p: ppo_loss(p, nets, batch, cfg))(params)
    ref = np_ppo_loss(params, batch, cfg)
    assert 0.0 < ref["clip_fraction"] < 1.0
    assert float(loss) == pytest.approx(ref["loss"], rel=1e-4, abs=1e-5), f"seed {seed}"
    for name, value in ref.items():
        assert float(metrics[name]) == pytest.approx(value, rel=1e-4, abs=1e-5), (name, seed)

    # The gradient along a random direction matches a central difference of the numpy loss.
    grads = jax.jit(jax.grad(lambda p: ppo_loss(p, nets, batch, cfg)[0]))(params)
    direction = jax.tree.map(lambda x: rng.standard_normal(x.shape), params)
    if mode == "fixed":  # the fixed log-std is a constant of the loss
        direction = direction.replace(log_std=np.zeros(2))
    slope = sum(float(np.sum(np.asarray(g, np.float64) * d))
                for g, d in zip(jax.tree.leaves(grads), jax.tree.leaves(direction)))
    h = 1e-6
    shifted = [jax.tree.map(lambda x, d: np.asarray(x, np.float64) + s * h * d, params, direction)
               for s in (1, -1)]
    numeric = (np_ppo_loss(shifted[0], batch, cfg)["loss"]
               - np_ppo_loss(shifted[1], batch, cfg)["loss"]) / (2 * h)
    assert slope == pytest.approx(numeric, rel=2e-3, abs=1e-4), f"seed {seed}"


def test_explained_variance():
    returns = jnp.asarray([1.0, 2.0, 3.0, 4.0])
    assert float(explained_variance(returns, returns)) == pytest.approx(1.0)
    assert float(explained_variance(jnp.full(4, 2.5), returns)) == pytest.approx(0.0)
    assert float(explained_variance(returns, jnp.ones(4))) == 0.0


def test_aggregate_env_metrics():
    done = jnp.asarray([[0.0, 1.0], [1.0, 0.0], [1.0, 0.0]])
    metrics = {
        "episode/done": done,
        "episode/return": jnp.asarray([[9.0, 2.0], [4.0, 9.0], [6.0, 9.0]]),
        "reward/progress": jnp.asarray([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]]),
    }
    out = aggregate_env_metrics(metrics)
    assert set(out) == {"episode/count", "episode/return", "reward/progress"}
    assert float(out["episode/count"]) == 3.0
    assert float(out["episode/return"]) == pytest.approx(4.0)  # (2 + 4 + 6) / 3
    assert float(out["reward/progress"]) == pytest.approx(3.5)
    none = aggregate_env_metrics({**metrics, "episode/done": jnp.zeros((3, 2))})
    assert float(none["episode/return"]) == 0.0 and float(none["episode/count"]) == 0.0


# ----------------------------------------------------------------------------- toy contract


def test_toy_env_honours_the_contract():
    env = ToyEnv(max_steps=12)
    B, T = 16, 40

    @jax.jit
    def run(key):
        reset_key, act_key = jax.random.split(key)
        state = jax.vmap(env.reset)(jax.random.split(reset_key, B))

        def body(s, k):
            nxt = jax.vmap(env.step)(s, jax.random.normal(k, (B, 2)) * 1.5)
            return nxt, nxt
        return state, jax.lax.scan(body, state, jax.random.split(act_key, T))[1]

    first, traj = run(jax.random.PRNGKey(0))
    assert set(first.metrics) == set(traj.metrics)
    assert jax.tree.structure(first.info) == jax.tree.structure(
        jax.tree.map(lambda x: x[0], traj.info))
    done = np.asarray(traj.done, bool)
    trunc = np.asarray(traj.info["truncation"], bool)
    obs, final = np.asarray(traj.obs), np.asarray(traj.info["final_obs"])
    np.testing.assert_array_equal(obs[~done], final[~done])
    assert np.all(np.any(obs[done] != final[done], axis=-1))
    assert np.all(done[trunc])
    length = np.asarray(traj.metrics["episode/length"])
    np.testing.assert_array_equal(trunc, done & (length == 12) & (
        np.asarray(traj.metrics["episode/success"]) + np.asarray(traj.metrics["episode/collision"])
        == 0))
    assert trunc.any() and (done & ~trunc).any()
    np.testing.assert_array_equal(np.asarray(traj.metrics["episode/done"], bool), done)
    # episode/return is the sum of the episode's rewards where it ends.
    rewards = np.asarray(traj.reward)
    ret = np.asarray(traj.metrics["episode/return"])
    for b in range(B):
        acc = 0.0
        for t in range(T):
            acc += rewards[t, b]
            if done[t, b]:
                assert ret[t, b] == pytest.approx(acc, abs=1e-4)
                acc = 0.0


# --------------------------------------------------------------------------------- trainer

NUM_ENVS, UNROLL = 64, 16
CONFIG = TrainConfig(
    ppo=PPOConfig(num_envs=NUM_ENVS, unroll_length=UNROLL, num_minibatches=4, num_epochs=4,
                  learning_rate=3e-3, hidden_sizes=(32, 32),
                  total_timesteps=NUM_ENVS * UNROLL * 40),
    iterations_per_chunk=5,
)


@pytest.fixture(scope="module")
def trainer():
    return make_train(CONFIG, ToyEnv())


@pytest.fixture(scope="module")
def jit_train(trainer):
    return jax.jit(trainer.train)


@pytest.fixture(scope="module")
def trained(jit_train):
    return jit_train(jax.random.PRNGKey(0))


def test_strong_types_drops_weak_types_and_keeps_typed_keys():
    tree = _strong_types({"x": jnp.array(1.0), "key": jax.random.key(0), "n": jnp.int32(3)})
    assert not tree["x"].weak_type and tree["x"].dtype == jnp.float32
    assert jnp.issubdtype(tree["key"].dtype, jax.dtypes.prng_key)
    assert tree["n"].dtype == jnp.int32


def test_run_length(trainer):
    assert trainer.steps_per_iteration == NUM_ENVS * UNROLL
    assert trainer.num_chunks == 8 and trainer.num_iterations == 40
    rounded = make_train(TrainConfig(ppo=PPOConfig(num_envs=8, unroll_length=4, num_minibatches=2,
                                                   total_timesteps=100), iterations_per_chunk=2),
                         ToyEnv())
    assert rounded.num_chunks == 2 and rounded.num_iterations == 4  # 128 >= 100 steps
    with pytest.raises(ValueError, match="total_timesteps"):
        make_train(TrainConfig(ppo=PPOConfig(total_timesteps=2**31)), ToyEnv())
    with pytest.raises(ValueError, match="num_minibatches"):
        make_train(TrainConfig(ppo=PPOConfig(num_envs=6, unroll_length=5, num_minibatches=4)),
                   ToyEnv())


def test_training_improves_return(trainer, trained):
    state, metrics = trained
    assert metrics["rollout/reward"].shape == (trainer.num_iterations,)
    assert {"ppo/loss", "ppo/policy_loss", "ppo/value_loss", "ppo/entropy", "ppo/approx_kl",
            "ppo/clip_fraction", "ppo/explained_variance", "ppo/grad_norm", "ppo/policy_std",
            "rollout/reward", "episode/return", "episode/success", "episode/count",
            "reward/progress", "nan"} <= set(metrics)
    assert float(jnp.max(metrics["nan"])) == 0.0
    early = float(jnp.mean(metrics["rollout/reward"][:3]))
    late = float(jnp.mean(metrics["rollout/reward"][-5:]))
    print(f"mean reward per step: first 3 iterations {early:.4f}, last 5 {late:.4f}")
    assert late > early + 0.05
    assert float(jnp.mean(metrics["episode/success"][-5:])) > 0.8
    assert float(jnp.mean(metrics["ppo/explained_variance"][-5:])) > 0.5
    assert int(state.iteration) == trainer.num_iterations
    assert int(state.env_steps) == trainer.num_iterations * trainer.steps_per_iteration
    # The fixed std is never trained.
    np.testing.assert_array_equal(state.params.log_std,
                                  np.full(2, 0.5 * math.log(0.6), np.float32))


def test_train_is_deterministic(jit_train, trained):
    again, metrics = jit_train(jax.random.PRNGKey(0))
    for a, b in zip(jax.tree.leaves(trained[0].params), jax.tree.leaves(again.params)):
        np.testing.assert_array_equal(a, b)
    other, _ = jit_train(jax.random.PRNGKey(1))
    assert not np.array_equal(other.params.actor["params"]["MLP_0"]["Dense_0"]["kernel"],
                              again.params.actor["params"]["MLP_0"]["Dense_0"]["kernel"])


def test_train_chunk_compiles_once_and_matches_train(trainer, trained):
    state = trainer.init(jax.random.PRNGKey(0))
    chunks = []
    for _ in range(trainer.num_chunks):
        state, metrics = trainer.train_chunk(state)
        chunks.append(metrics)
    assert trainer.train_chunk._cache_size() == 1
    assert chunks[0]["rollout/reward"].shape == (CONFIG.iterations_per_chunk,)
    for a, b in zip(jax.tree.leaves(trained[0].params), jax.tree.leaves(state.params)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.concatenate([m["rollout/reward"] for m in chunks]),
                               trained[1]["rollout/reward"], rtol=1e-4, atol=1e-6)


@pytest.fixture(scope="module")
def axis_trainer():
    """Two data-parallel members sharing CONFIG's work: each steps NUM_ENVS environments."""
    config = dataclasses.replace(CONFIG, ppo=dataclasses.replace(CONFIG.ppo,
                                                                 num_envs=2 * NUM_ENVS))
    return make_train(config, ToyEnv(), axis_name="d")


@pytest.fixture(scope="module")
def mapped_chunk(axis_trainer):
    return jax.jit(jax.vmap(axis_trainer.chunk, axis_name="d"))


@pytest.mark.slow
def test_axis_name_split_batch_matches_one_device():
    """The global batch of one device, split over two members, gives the same updates with
    full-batch epochs: catches a psum where a pmean belongs and vice versa, and checks that
    environments and action noise are keyed globally."""
    full = dataclasses.replace(CONFIG, ppo=dataclasses.replace(
        CONFIG.ppo, num_envs=2 * NUM_ENVS, num_minibatches=1), iterations_per_chunk=2)
    single = make_train(full, ToyEnv())
    split = make_train(full, ToyEnv(), axis_name="d")
    state = single.init(jax.random.PRNGKey(3))
    halves = state.replace(
        env_state=jax.tree.map(lambda x: x.reshape(2, NUM_ENVS, *x.shape[1:]), state.env_state),
        **{k: jax.tree.map(lambda x: jnp.stack([x, x]), getattr(state, k))
           for k in ("params", "opt_state", "rng", "iteration", "env_steps", "hyper")})
    mapped, mapped_metrics = jax.jit(jax.vmap(split.chunk, axis_name="d"))(halves)
    ref, ref_metrics = single.train_chunk(state)
    for a, b in zip(jax.tree.leaves(ref.params), jax.tree.leaves(mapped.params)):
        np.testing.assert_allclose(b[0], a, rtol=1e-4, atol=1e-5)
        np.testing.assert_array_equal(b[0], b[1])
    for name, value in ref_metrics.items():
        # vmap may reorder float sums, so a ratio at the clip boundary can flip.
        atol = 1e-3 if name == "ppo/clip_fraction" else 1e-5
        np.testing.assert_allclose(mapped_metrics[name][0], value, rtol=1e-4, atol=atol,
                                   err_msg=name)
    np.testing.assert_array_equal(mapped.env_steps[0], ref.env_steps)


@pytest.mark.slow
def test_axis_name_members_stay_in_sync(axis_trainer, mapped_chunk):
    keys = jnp.stack([jax.random.PRNGKey(5)] * 2)  # the same key on every member
    state = jax.vmap(axis_trainer.init, axis_name="d")(keys)
    obs = np.asarray(state.env_state.obs)
    assert obs.shape == (2, NUM_ENVS, 6)
    assert not np.array_equal(obs[0], obs[1])  # each member steps its own environments
    state, metrics = mapped_chunk(state)
    for leaf in jax.tree.leaves(state.params):
        np.testing.assert_array_equal(leaf[0], leaf[1])
    for name, value in metrics.items():
        np.testing.assert_array_equal(value[0], value[1], err_msg=name)
    assert not np.array_equal(state.env_state.obs[0], state.env_state.obs[1])
    expected_steps = CONFIG.iterations_per_chunk * 2 * NUM_ENVS * UNROLL
    np.testing.assert_array_equal(state.env_steps, [expected_steps] * 2)


def test_linear_lr_schedule_decays_to_zero_over_the_run(fresh_seed):
    """With lr_schedule='linear', Adam's step shrinks linearly: the update of a constant unit
    gradient at step k is lr * (1 - k / n), and 0 from step n on; 'constant' keeps lr."""
    from mjxnav.config import ConfigError
    from mjxnav.learn.ppo import make_optimizer

    lr, n = float(np.random.default_rng(fresh_seed).uniform(1e-4, 1e-2)), 10
    params = {"w": jnp.zeros(3)}
    grads = {"w": jnp.ones(3)}
    for schedule, expect in (("linear", lambda k: lr * max(0.0, 1 - k / n)), ("constant", lambda k: lr)):
        ppo = PPOConfig(learning_rate=lr, lr_schedule=schedule, max_grad_norm=0.0)
        opt = make_optimizer(ppo, n)
        state = opt.init(params)
        for k in range(n + 2):
            updates, state = opt.update(grads, state, params)
            # Adam's first step on a constant gradient is -lr exactly (bias-corrected m / sqrt(v)).
            np.testing.assert_allclose(-np.asarray(updates["w"]), expect(k), rtol=1e-3, atol=1e-9)
    with pytest.raises(ConfigError, match="lr_schedule"):
        make_optimizer(PPOConfig(lr_schedule="linear"))
    from mjxnav.config import validate_ppo

    with pytest.raises(ConfigError, match="ppo.lr_schedule"):
        validate_ppo(PPOConfig(lr_schedule="cosine"))


@pytest.mark.slow
def test_privileged_critic_with_the_conv_encoder_runs_an_iteration():
    """The conv LiDAR encoder with a privileged critic on NavEnv (tiny preset): the critic
    convolves the ranges of its observation part and feeds the privileged features to its MLP;
    one PPO iteration changes both networks and stays finite. A toy env without a LiDAR is
    refused in one line."""
    from mjxnav.config import ConfigError, preset
    from mjxnav.task.env import NavEnv

    cfg = preset("tiny")
    cfg = dataclasses.replace(cfg, ppo=dataclasses.replace(
        cfg.ppo, lidar_encoder="conv", privileged_critic=True, num_envs=8, unroll_length=8))
    env = NavEnv(cfg.env)
    trainer = make_train(cfg, env)
    assert trainer.networks.critic_input_size == 423 + env.privileged_size
    state = trainer.init(jax.random.PRNGKey(0))
    critic = state.params.critic["params"]
    assert critic["LidarConv_0"]["Conv_0"]["kernel"].shape == (8, 1, 16)
    assert critic["MLP_0"]["Dense_0"]["kernel"].shape == (50 * 32 + 6 + env.privileged_size, 32)
    before = jax.tree.map(np.asarray, state.params)
    state, metrics = jax.jit(trainer.iteration)(state)
    assert float(metrics["nan"]) == 0.0 and np.isfinite(float(metrics["ppo/loss"]))
    for name in ("actor", "critic"):
        conv = getattr(state.params, name)["params"]["LidarConv_0"]["Conv_0"]["kernel"]
        assert not np.array_equal(conv, getattr(before, name)["params"]["LidarConv_0"]["Conv_0"]["kernel"])
    with pytest.raises(ConfigError, match='lidar_encoder="conv" needs an observation with a LiDAR'):
        make_train(dataclasses.replace(CONFIG, ppo=dataclasses.replace(CONFIG.ppo, lidar_encoder="conv")),
                   ToyEnv())
