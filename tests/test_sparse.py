import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import traverse_util

from fdrl_jax import sparse
from fdrl_jax.client import drop_grow_agent
from fdrl_jax.td3 import init_agent, make_td3, update_actor, update_critic, update_targets
from fdrl_jax.replay import Batch
from tests.helpers import small_config


def flat(tree):
    return traverse_util.flatten_dict(tree)


def test_er_count_formula_and_paper_xi():
    # S = 0.5, H = 256 gives the paper's xi = 64 and a 50%-sparse square hidden layer.
    assert sparse.er_xi(0.5, 256) == 64.0
    assert sparse.er_count(256, 256, 64.0) == 32768
    # P = 64 * 259 / 768 > 1: dense input layer of Pendulum's actor.
    assert sparse.er_count(3, 256, 64.0) == 768
    # P = 64 * 516 / (260 * 256) = 0.49615..., k = round(P * 66560) = 33024
    assert sparse.er_count(260, 256, 64.0) == 33024


@pytest.mark.parametrize("shape,xi", [((16, 16), 4.0), ((20, 16), 4.0), ((16, 1), 4.0), ((7, 30), 2.5)])
def test_er_mask_exact_count(shape, xi):
    for seed in range(3):
        m = sparse.er_mask(jax.random.key(seed), shape, xi)
        assert m.dtype == jnp.bool_ and m.shape == shape
        assert int(m.sum()) == sparse.er_count(*shape, xi)


def test_smallest_k_equals_stable_argsort_ranks_with_ties_and_infs():
    # The reference: rank by a stable argsort (ties to the lower index), keep rank < k.
    rng = np.random.default_rng(0)
    fn = jax.jit(sparse.smallest_k)
    for trial in range(40):
        n = int(rng.integers(1, 60))
        scores = rng.integers(-3, 4, n).astype(np.float32)  # many ties
        scores[rng.random(n) < 0.2] = np.inf
        if trial % 3 == 0:
            scores = -np.abs(scores)  # -0.0 and 0.0 together, as in top-k of |w|
        rank = np.empty(n, int)
        rank[np.argsort(scores, kind="stable")] = np.arange(n)
        for k in (0, 1, n // 2, n - 1, n, n + 2):
            np.testing.assert_array_equal(np.asarray(fn(jnp.asarray(scores), k)), rank < k)


def test_smallest_k_rows_of_mixed_lengths_equal_smallest_k_of_each_row():
    # rows of equal length are stacked and selected in one loop; each row keeps its own k
    rng = np.random.default_rng(1)
    rows = [rng.integers(-3, 4, shape).astype(np.float32) for shape in ((3, 7), (1, 12), (2, 7), (1, 1))]
    ks = [np.array([0, 3, 7]), np.array([5]), np.array([8, 2]), np.array([1])]
    got = jax.jit(sparse.smallest_k_rows)([jnp.asarray(r) for r in rows], [jnp.asarray(k) for k in ks])
    assert [g.shape for g in got] == [r.shape for r in rows]
    for g, r, k in zip(got, rows, ks):
        for row, picked, kk in zip(r, np.asarray(g), k):
            np.testing.assert_array_equal(picked, np.asarray(sparse.smallest_k(jnp.asarray(row), kk)))
            assert picked.sum() == min(kk, row.size)
    assert sparse.smallest_k_rows([], []) == []


def test_agent_init_exact_layer_counts_and_masked_weights():
    config = small_config()  # hidden 16, S 0.5 -> xi 4
    td3 = make_td3(config, 3, 1, 2.0)
    agent = init_agent(td3, jax.random.key(0), jax.random.key(1))
    xi = sparse.er_xi(0.5, 16)
    for net in (agent.actor, agent.critic, agent.aux):
        for path, m in flat(net.masks).items():
            n_in, n_out = m.shape[-2:]
            counts = np.asarray(jnp.sum(m, axis=(-2, -1))).reshape(-1)
            assert (counts == sparse.er_count(n_in, n_out, xi)).all(), path
            w = flat(net.params)[path]
            assert not np.any(np.asarray(w)[~np.asarray(m)]), "weights outside the mask must be 0"
    # the two stacked critics draw different masks
    c = flat(agent.critic.masks)[("SparseMLP_0", "SparseDense_1", "kernel")]
    assert not np.array_equal(np.asarray(c[0]), np.asarray(c[1]))
    report = sparse.sparsity_report(agent.actor.masks)
    assert report["SparseMLP_0/SparseDense_1/kernel"] == pytest.approx(1 - sparse.er_count(16, 16, xi) / 256)
    assert report["SparseMLP_0/SparseDense_0/kernel"] == 0.0  # 3x16: P >= 1, dense


def test_drop_grow_layer_semantics():
    key = jax.random.key(3)
    w = jax.random.normal(key, (8, 10))
    m = sparse.er_mask(jax.random.key(4), (8, 10), 2.0)
    w = jnp.where(m, w, 0.0)
    new_w, new_m, changed = sparse.drop_grow_layer(jax.random.key(5), w, m, jnp.asarray(0.25))
    active = int(m.sum())
    n = int(round(0.25 * active))
    assert int(new_m.sum()) == active  # count preserved
    dropped = np.asarray(m & ~new_m)
    grown = np.asarray(~m & new_m)
    assert dropped.sum() == n and grown.sum() == n
    # the dropped are exactly the n smallest |w| among the active
    act_abs = np.sort(np.abs(np.asarray(w)[np.asarray(m)]))
    assert np.abs(np.asarray(w)[dropped]).max() <= act_abs[n - 1] + 0.0
    assert np.all(np.asarray(new_w)[grown] == 0.0)  # regrown weights start at exactly 0
    assert np.all(np.asarray(new_w)[~np.asarray(new_m)] == 0.0)
    kept = np.asarray(m & new_m)
    np.testing.assert_array_equal(np.asarray(new_w)[kept], np.asarray(w)[kept])
    np.testing.assert_array_equal(np.asarray(changed), dropped | grown)


def test_drop_grow_dense_layer_is_unchanged():
    w = jnp.arange(12.0).reshape(3, 4) + 1
    m = jnp.ones((3, 4), bool)
    new_w, new_m, changed = sparse.drop_grow_layer(jax.random.key(0), w, m, jnp.asarray(0.5))
    np.testing.assert_array_equal(new_w, w)
    assert bool(new_m.all()) and not bool(changed.any())


def _train_batch(key, n=8):
    k = jax.random.split(key, 4)
    return Batch(
        obs=jax.random.normal(k[0], (n, 3)),
        action=jax.random.uniform(k[1], (n, 1), minval=-2, maxval=2),
        reward=jax.random.normal(k[2], (n,)),
        next_obs=jax.random.normal(k[3], (n, 3)),
        terminated=jnp.zeros((n,)),
    )


def _train(td3, agent, steps: int, batch_at):
    """`steps` critic, actor and target updates, batch `batch_at(i)` and key 10 + i at step i (jitted)."""
    def one(i, agent):
        batch = batch_at(i)
        agent, _ = update_critic(td3, agent, batch, jax.random.fold_in(jax.random.key(10), i))
        agent, _ = update_actor(td3, agent, batch)
        return update_targets(td3, agent)

    return jax.jit(lambda a: jax.lax.fori_loop(0, steps, one, a))(agent)


def test_drop_grow_agent_counts_and_adam_moments_reset():
    config = small_config()
    td3 = make_td3(config, 3, 1, 2.0)
    agent = init_agent(td3, jax.random.key(0), jax.random.key(1))
    batch = _train_batch(jax.random.key(2))
    agent = _train(td3, agent, 3, lambda i: batch)  # nonzero Adam moments everywhere active
    before = agent
    after = jax.jit(drop_grow_agent)(agent, jax.random.key(7), jnp.asarray(0.3))
    for name in ("actor", "critic", "aux"):
        old, new = getattr(before, name), getattr(after, name)
        adam = new.opt_state[0]
        assert isinstance(adam, optax.ScaleByAdamState)
        for path, m_new in flat(new.masks).items():
            m_old = flat(old.masks)[path]
            np.testing.assert_array_equal(sparse.layer_counts(m_new), sparse.layer_counts(m_old))
            changed = np.asarray(m_new != m_old)
            grown = np.asarray(m_new & ~m_old)
            assert np.all(np.asarray(flat(new.params)[path])[grown] == 0.0)
            old_adam = old.opt_state[0]
            for moment, old_moment in ((adam.mu, old_adam.mu), (adam.nu, old_adam.nu)):
                v, v_old = np.asarray(flat(moment)[path]), np.asarray(flat(old_moment)[path])
                assert np.all(v[changed] == 0.0)
                np.testing.assert_array_equal(v[~changed], v_old[~changed])
                if changed.any() and name != "aux":  # the aux model was not trained here
                    assert np.any(v_old[changed] != 0.0)  # there was something to reset
        # the sparse hidden layers really changed
        hidden = ("SparseMLP_0", "SparseDense_1", "kernel")
        assert bool((flat(new.masks)[hidden] != flat(old.masks)[hidden]).any())
    # targets gated by the new online masks
    for path, m in flat(after.critic.masks).items():
        assert not np.any(np.asarray(flat(after.critic_target)[path])[~np.asarray(m)])


def test_masks_unchanged_by_optimizer_steps():
    config = small_config()
    td3 = make_td3(config, 3, 1, 2.0)
    agent = init_agent(td3, jax.random.key(0), jax.random.key(1))
    masks0 = (agent.actor.masks, agent.critic.masks)
    agent = _train(td3, agent, 5, lambda i: _train_batch(jax.random.fold_in(jax.random.key(0), i)))
    chex.assert_trees_all_equal((agent.actor.masks, agent.critic.masks), masks0)
    for net, target in ((agent.actor, agent.actor_target), (agent.critic, agent.critic_target)):
        for path, m in flat(net.masks).items():
            assert not np.any(np.asarray(flat(net.params)[path])[~np.asarray(m)])
            assert not np.any(np.asarray(flat(target)[path])[~np.asarray(m)])
    # masks are not in what the optimizer sees
    assert "masks" not in str(jax.tree.structure(agent.actor.opt_state))


def test_prune_layer_topk_exact_and_ties():
    w = jnp.array([[0.5, -3.0, 1.0], [1.0, 0.0, -2.0]])
    pruned, keep = sparse.prune_layer(w, jnp.asarray(3))
    np.testing.assert_array_equal(keep, [[False, True, True], [False, False, True]])  # tie 1.0: lower index
    np.testing.assert_array_equal(pruned, [[0.0, -3.0, 1.0], [0.0, 0.0, -2.0]])


def test_prune_computed_k_does_not_recompile():
    @jax.jit
    @chex.assert_max_traces(n=1)
    def f(w, k):
        return sparse.prune_layer(w, k)

    chex.clear_trace_counter()
    w = jax.random.normal(jax.random.key(0), (2, 16, 8))
    for k in (5, 17, 64, 128):
        _, keep = f(w, jnp.asarray([k, k // 2]))
        np.testing.assert_array_equal(jnp.sum(keep, axis=(-2, -1)), [k, k // 2])


def test_prune_global_budget():
    params = {"a": {"kernel": jnp.array([[1.0, 5.0], [2.0, 0.1]])}, "b": {"kernel": jnp.array([[4.0, 3.0, 0.2]])}}
    masks = jax.tree.map(lambda x: jnp.ones(x.shape, bool), params)
    budgets = {"a": {"kernel": jnp.asarray(2)}, "b": {"kernel": jnp.asarray(2)}}
    p, m = sparse.prune(params, masks, budgets, "global")
    # total 4 largest: 5, 4, 3, 2
    np.testing.assert_array_equal(m["a"]["kernel"], [[False, True], [True, False]])
    np.testing.assert_array_equal(m["b"]["kernel"], [[True, True, False]])
    p, m = sparse.prune(params, masks, budgets, "layer")
    np.testing.assert_array_equal(m["a"]["kernel"], [[False, True], [True, False]])
    np.testing.assert_array_equal(m["b"]["kernel"], [[True, True, False]])


def test_cosine_drop_schedule():
    assert float(sparse.drop_fraction_at(0.1, "cosine", jnp.asarray(0), 100)) == pytest.approx(0.1)
    assert float(sparse.drop_fraction_at(0.1, "cosine", jnp.asarray(50), 100)) == pytest.approx(0.05)
    assert float(sparse.drop_fraction_at(0.1, "cosine", jnp.asarray(100), 100)) == pytest.approx(0.0, abs=1e-7)
    assert float(sparse.drop_fraction_at(0.1, "constant", jnp.asarray(70), 100)) == pytest.approx(0.1)
