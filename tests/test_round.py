import dataclasses
import re

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import traverse_util

from fdrl_jax import sparse
from fdrl_jax.communication import payload_bytes
from fdrl_jax.flower.codec import decode, encode, wire_bytes
from fdrl_jax.config import SparseConfig, TD3Config
from fdrl_jax.round import _make_federation
from fdrl_jax.strategies import average_network, make_strategy
from tests.helpers import (compiled_local_phase, copied_bytes, hlo_computations, key_data, make_env, run_rounds,
                           small_config)


def test_fedavg_of_hand_made_client_pytrees():
    variables = {
        "params": {"d": {"kernel": jnp.array([[[1.0, 0.0]], [[3.0, 4.0]], [[5.0, 8.0]]]), "bias": jnp.array([[1.0], [2.0], [6.0]])}},
        "masks": {"d": {"kernel": jnp.array([[[True, False]], [[True, True]], [[True, True]]])}},
    }
    out = average_network(variables, jnp.ones(3))
    np.testing.assert_allclose(out["params"]["d"]["kernel"], [[3.0, 4.0]])
    np.testing.assert_allclose(out["params"]["d"]["bias"], [3.0])
    np.testing.assert_array_equal(out["masks"]["d"]["kernel"], [[True, True]])  # union support
    w = jnp.array([1.0, 1.0, 2.0])  # normalised to 1/4, 1/4, 1/2
    out = average_network(variables, w)
    np.testing.assert_allclose(out["params"]["d"]["kernel"], [[0.25 + 0.75 + 2.5, 1.0 + 4.0]])
    out = average_network(variables, jnp.ones(3), "holders")
    np.testing.assert_allclose(out["params"]["d"]["kernel"], [[3.0, 6.0]])  # second entry: (4 + 8) / 2
    np.testing.assert_allclose(out["params"]["d"]["bias"], [3.0])


def test_payload_bytes_dense_and_sparse_by_hand():
    payload = {
        "net": {
            "params": {"l": {"kernel": jnp.zeros((10, 10)), "bias": jnp.zeros(10)}},
            "masks": {"l": {"kernel": jnp.zeros((10, 10), bool).at[0, :7].set(True)}},
        },
        "extra": jnp.zeros(5),
    }
    dense, sparse_bytes = payload_bytes(payload)
    assert float(dense) == 4 * (100 + 10 + 5)
    # 7 values + min(bitmask 13 bytes, 7 two-byte indices = 14) + dense bias + dense extra
    assert float(sparse_bytes) == 4 * 7 + 13 + 4 * 10 + 4 * 5
    # a non-zero outside the mask (AFedPG's change of a dropped weight) is sent too, and the mask with it
    payload["net"]["params"]["l"]["kernel"] = payload["net"]["params"]["l"]["kernel"].at[5, 5].set(0.5)
    _, with_outside = payload_bytes(payload)
    assert float(with_outside) == 4 * 8 + 13 + 13 + 4 * 10 + 4 * 5  # 8 values, their positions, the mask
    arrays = encode(payload, sparse=True)
    assert wire_bytes(arrays) == float(with_outside) and arrays["net/params/l/kernel#values"].shape == (8,)
    back = decode(arrays, payload)
    np.testing.assert_array_equal(back["net"]["masks"]["l"]["kernel"], payload["net"]["masks"]["l"]["kernel"])
    np.testing.assert_array_equal(back["net"]["params"]["l"]["kernel"], payload["net"]["params"]["l"]["kernel"])


@pytest.fixture(scope="module")
def st_runs():
    """Ours+QAvg with drop/grow every 3 updates, 2 runs x 3 clients, 5 rounds in chunks of 2 (the last one
    partial), the round vmapped over runs: (config, final state, metrics, traces), read by several tests."""
    config = small_config(rounds=5, local_steps=10, seeds=2,
                          sparse=SparseConfig(sparsity=0.5, topology_interval=3, drop_fraction=0.3))
    return (config, *run_rounds(config, 2, seeds=2))


def test_round_compiles_once_over_chunks_and_st_budgets_stay_exact(st_runs):
    # 5 rounds in chunks of 2: the last chunk is partial and must reuse the same program
    config, state, metrics, traces = st_runs
    assert traces["chunk"] == 1
    assert metrics["eval_return"].shape == (2, 5, 3)
    assert np.all(np.isfinite(metrics["eval_return"]))
    xi = sparse.er_xi(0.5, config.td3.hidden)
    clients = state.clients
    for name in ("actor", "critic", "aux"):
        net = getattr(clients.agent, name)
        for path, m in traverse_util.flatten_dict(net.masks).items():
            expected = sparse.er_count(m.shape[-2], m.shape[-1], xi)
            counts = np.asarray(jnp.sum(m, axis=(-2, -1)))  # (runs, clients[, 2])
            assert (counts == expected).all(), (name, path)
            w = np.asarray(traverse_util.flatten_dict(net.params)[path])
            assert not np.any(w[~np.asarray(m)])
    # after download every client holds the pruned global actor (QAvg broadcasts it)
    hidden = ("SparseMLP_0", "SparseDense_1", "kernel")
    masks = np.asarray(traverse_util.flatten_dict(clients.agent.actor.masks)[hidden])
    assert (masks == masks[:, :1]).all()
    global_mask = np.asarray(traverse_util.flatten_dict(state.server["global"]["actor"]["masks"])[hidden])
    np.testing.assert_array_equal(global_mask, masks[:, 0])
    # aux models stay local and differ between clients
    aux = np.asarray(traverse_util.flatten_dict(clients.agent.aux.masks)[hidden])
    assert not (aux == aux[:, :1]).all()
    # sparse upload is smaller than dense and constant across rounds (exact budgets)
    up = metrics["upload_bytes_sparse"]
    assert (up < metrics["upload_bytes_dense"]).all() and (up == up[0, 0, 0]).all()
    # seeds differ
    assert not np.allclose(metrics["eval_return"][0], metrics["eval_return"][1])


def test_dense_baseline_has_full_masks_and_no_aux():
    config = small_config(method="qavg", st=False, am=False, rounds=2)
    state, metrics, _ = run_rounds(config)
    assert state.clients.agent.aux is None
    for m in jax.tree.leaves(state.clients.agent.actor.masks):
        assert bool(np.all(m))
    np.testing.assert_allclose(metrics["upload_bytes_dense"], metrics["upload_bytes_dense"][0, 0, 0])
    assert "aux_l2" not in metrics and "aux_step_norm" not in metrics  # no AM: its metrics are not recorded


def test_seeds_batched_equal_separate_runs(st_runs):
    config, _, batched, _ = st_runs
    _, single, _ = run_rounds(config, 2, seeds=1)
    np.testing.assert_allclose(batched["eval_return"][0], single["eval_return"][0], rtol=2e-4, atol=1e-3)


def test_runs_round_on_one_flat_axis_equals_the_round_vmapped_over_runs(st_runs):
    # ST with drop/grow and AM, 2 runs x 3 clients, 5 rounds in chunks of 2 (the last one partial)
    config, nested_state, nested, _ = st_runs
    flat_state, flat, traces = run_rounds(config, 2, seeds=2, flat=True)
    assert traces["chunk"] == 1 and set(flat) == set(nested)
    for name in nested:
        assert flat[name].shape == nested[name].shape == (2, 5, 3), name
        np.testing.assert_allclose(flat[name], nested[name], rtol=1e-5, atol=1e-6, err_msg=name)
    compared = lambda s: jax.tree.leaves((s.clients.agent.actor.masks, s.clients.agent.aux.masks, s.server))
    for x, y in zip(compared(flat_state), compared(nested_state)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-6)
    assert not np.allclose(flat["eval_return"][0], flat["eval_return"][1])  # the runs stayed apart


@pytest.mark.parametrize("method,st,am", [("QAvg", True, True), ("FedKL", False, False)])
def test_runs_init_equals_init_vmapped_over_runs(method, st, am):
    config = small_config(method=method, st=st, am=am)
    env = dataclasses.replace(make_env(config), noise_leaf=True)  # psi per run, as batched cells have it
    fed = _make_federation(config, env, make_strategy(config, env))
    keys, noise = jax.random.split(jax.random.key(3), 2), jnp.array([0.1, 0.3])
    nested = jax.jit(jax.vmap(fed.init))(keys, noise)
    chex.assert_trees_all_equal(key_data(jax.jit(fed.runs_init)(keys, noise)), key_data(nested))
    assert not np.array_equal(nested.clients.centre["obs_noise"][0], nested.clients.centre["obs_noise"][1])


@pytest.mark.slow
def test_end_to_end_learning_improves_return():
    config = small_config(
        task="pendulum", clients=3, rounds=30, local_steps=100, seed=1,
        td3=TD3Config(hidden=64, batch_size=64, warmup_steps=300),
    )
    _, metrics, _ = run_rounds(config, rounds_per_chunk=10)
    curve = metrics["eval_return"][0].mean(-1)
    early, late = curve[:5].mean(), curve[-5:].mean()
    assert late > early + 300, (early, late)


def test_local_phase_in_segments_equals_scanning_the_step():
    # drop/grow every 3 updates, warm-up 10 and 7 steps a phase: drop/grow falls at varied places in the
    # phases (after steps 12, 15, 18, ...), and one phase straddles the end of warm-up
    config = small_config(method="QAvg", st=True, am=True, local_steps=7,
                          td3=TD3Config(hidden=16, batch_size=8, warmup_steps=10),
                          sparse=SparseConfig(sparsity=0.5, topology_interval=3, drop_fraction=0.3))
    env = make_env(config)
    fed = _make_federation(config, env, make_strategy(config, env))
    client = fed.client
    state = jax.jit(jax.vmap(fed.init))(jax.random.split(jax.random.key(5), 1)).clients
    state = jax.tree.map(lambda x: x[0], state)  # one run: (clients, ...)
    segmented = jax.jit(jax.vmap(client.local_phase, in_axes=(0, None)))
    scanned = jax.jit(jax.vmap(lambda c, t0: jax.lax.scan(client.step, c, t0 + jnp.arange(7)), in_axes=(0, None)))
    a, b = state, state
    for t0 in range(0, 28, 7):
        a, metrics = segmented(a, jnp.int32(t0))
        b, per_step = scanned(b, jnp.int32(t0))
        for name in ("critic_loss", "actor_loss", "aux_l1"):
            n = np.asarray(per_step[name + "_n"]).sum(1)
            mean = np.where(n > 0, (np.asarray(per_step[name]) * np.asarray(per_step[name + "_n"])).sum(1), 0.0)
            np.testing.assert_allclose(np.asarray(metrics[name]), mean / np.maximum(n, 1), rtol=1e-6)
            np.testing.assert_array_equal(np.asarray(metrics[name + "_n"]), n)
    for x, y in zip(jax.tree.leaves(key_data(a)), jax.tree.leaves(key_data(b))):
        if jnp.issubdtype(x.dtype, jnp.floating):  # the two programs fuse differently: equal to an ulp or so
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-9)
        else:  # masks, keys, counters
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # drop/grow did run: the masks moved from their initial draw while each layer kept its count
    before = jax.tree.leaves(state.agent.actor.masks)
    after = jax.tree.leaves(a.agent.actor.masks)
    assert any(np.any(np.asarray(m0) != np.asarray(m1)) for m0, m1 in zip(before, after))
    for m0, m1 in zip(before, after):
        np.testing.assert_array_equal(np.asarray(m0).sum((-2, -1)), np.asarray(m1).sum((-2, -1)))


def _step_loop_copies(hlo_text: str, dtype: str) -> int:
    """Bytes of `dtype` copies (outside fusions) run in each iteration of the innermost loop that does
    matmuls (the local step's loop): its body and every computation it calls, fusions excepted."""
    comps, fused = hlo_computations(hlo_text)

    def reach(name, seen):
        if name in seen or name not in comps:
            return seen
        seen.add(name)
        for line in comps[name].splitlines()[1:]:
            callees = re.findall(r"(?:body|condition|to_apply|calls)=%?([\w.\-]+)", line)
            for group in re.findall(r"branch_computations=\{([^}]*)\}", line):
                callees += [c.strip().lstrip("%") for c in group.split(",")]
            for c in callees:
                reach(c, seen)
        return seen

    bodies = set(re.findall(r" while\(.*?body=%?([\w.\-]+)", hlo_text))
    with_dots = {b for b in bodies if any(" dot(" in comps[c] or "custom-call" in comps[c] for c in reach(b, set()))}
    inner = [b for b in with_dots if not any(o in reach(b, set()) - {b} for o in with_dots)]
    assert len(inner) == 1, inner
    return sum(copied_bytes(comps[c], dtype) for c in reach(inner[0], set()) - fused)


def test_compiled_local_step_leaves_the_masks_in_place():
    """ST's masks change only at drop/grow. With drop/grow's conditional inside the step's loop, XLA
    copied every mask twice per step; `local_phase` runs it between segments of steps instead."""
    config = small_config(method="Ours+QAvg", clients=4, td3=TD3Config(hidden=64, batch_size=8, warmup_steps=10),
                          sparse=SparseConfig(sparsity=0.5, topology_interval=5))
    text, state = compiled_local_phase(config)
    masks = sum(x.size for x in jax.tree.leaves((state.agent.actor.masks, state.agent.critic.masks,
                                                 state.agent.aux.masks)))
    assert _step_loop_copies(text, "pred") < 0.05 * masks  # inside the step: 2x the masks' bytes


@pytest.mark.parametrize("method", ["Ours+QAvg", "QAvg"])  # drop/grow's segments, and the plain scan
def test_compiled_local_phase_keeps_no_buffer_of_the_steps_metrics(method):
    """Each metric is a running total in the step loop's carry: nothing the size of the phase's 37 steps
    is written per step."""
    config = small_config(method=method, clients=4, local_steps=37,
                          sparse=SparseConfig(sparsity=0.5, topology_interval=5))
    text, _ = compiled_local_phase(config)
    assert re.search(r"f32\[4,37\]", text) is None
