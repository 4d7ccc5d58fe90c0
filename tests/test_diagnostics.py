"""The round's diagnostics (fdrl_jax.diagnostics): each measure by hand, their reduction over steps, and in
a compiled round: where nothing is pruned they say so exactly, and recording them changes nothing else."""
import dataclasses
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from fdrl_jax import diagnostics
from fdrl_jax.client import _reduce_steps, _zeros_metrics
from fdrl_jax.config import SparseConfig
from tests.helpers import run_rounds, small_config


def _masks(rows):
    return {"l": {"kernel": jnp.array(rows, bool)}}


def test_mask_overlaps_by_hand():
    # three clients' masks of one 1 x 4 kernel (a leading clients axis), and the global mask
    stacked = _masks([[[1, 1, 0, 0]], [[1, 0, 1, 0]], [[1, 1, 1, 1]]])
    global_mask = _masks([[1, 1, 0, 1]])
    clients, kept = diagnostics.mask_overlaps(stacked, global_mask)
    # client 0 {0,1}: shares {0} with client 1 and {0,1} with client 2 -> (1/2 + 2/2) / 2
    # client 1 {0,2}: (1/2 + 2/2) / 2; client 2 {0,1,2,3}: shares 2 with each -> (2/4 + 2/4) / 2
    np.testing.assert_allclose(clients, [0.75, 0.75, 0.5])
    np.testing.assert_allclose(kept, [1.0, 0.5, 0.75])  # {0,1}, {0}, {0,1,3} of each client's kept


def test_mask_changed_and_pruned_mass_by_hand():
    before = {"a": jnp.array([[1, 1, 0, 0]], bool), "b": jnp.array([[1, 0]], bool)}
    after = {"a": jnp.array([[1, 0, 1, 0]], bool), "b": jnp.array([[0, 1]], bool)}
    assert float(diagnostics.mask_changed(before, after)) == pytest.approx(2 / 3)  # 2 of the 3 active are new
    assert float(diagnostics.mask_changed(after, after)) == 0.0
    unpruned = {"l": {"kernel": jnp.array([[3.0, -1.0, 0.5, 0.5]]), "bias": jnp.array([10.0])}}
    pruned = {"l": {"kernel": jnp.array([[3.0, -1.0, 0.0, 0.0]]), "bias": jnp.array([10.0])}}
    mass = diagnostics.pruned_mass(unpruned, pruned, _masks([[1, 1, 0, 0]]))
    assert float(mass) == pytest.approx(1.0 / 5.0)  # kernels only: 1 of |3| + |-1| + 0.5 + 0.5 removed
    assert float(diagnostics.step_norm({"w": jnp.array([1.0, 2.0])}, {"w": jnp.array([4.0, -2.0])})) == 5.0


def test_steps_reduce_to_the_mean_or_the_maximum_where_recorded():
    steps = {name: jnp.zeros(4) for name in _zeros_metrics()}
    assert "q_abs_max_n" not in steps  # recorded with q: it shares q's flag
    steps |= {"q": jnp.array([1.0, 9.0, 3.0, 5.0]), "q_n": jnp.array([1.0, 0.0, 1.0, 1.0]),
              "q_abs_max": jnp.array([2.0, 50.0, 7.0, 4.0])}
    out = _reduce_steps(steps)
    assert float(out["q"]) == 3.0 and float(out["q_n"]) == 3.0  # (1 + 3 + 5) / 3: step 1 recorded nothing
    assert float(out["q_abs_max"]) == 7.0 and float(out["q_abs_max_n"]) == 3.0  # not the unrecorded step's 50
    assert float(out["actor_loss"]) == 0.0 and float(out["actor_loss_n"]) == 0.0


@pytest.fixture(scope="module")
def diagnosed_runs():
    """Ours+QAvg as tests/test_round.py's st_runs, every diagnostic recorded: (config, metrics)."""
    config = small_config(rounds=5, local_steps=10, seeds=2, diagnose_returns=True,
                          sparse=SparseConfig(sparsity=0.5, topology_interval=3, drop_fraction=0.3))
    return config, run_rounds(config, 2, seeds=2)[1]


def test_recording_the_diagnostics_changes_no_other_metric(diagnosed_runs):
    config, diagnosed = diagnosed_runs
    _, plain, _ = run_rounds(dataclasses.replace(config, diagnose_returns=False), 2, seeds=2)
    assert set(plain) < set(diagnosed)
    for name in plain:
        np.testing.assert_array_equal(diagnosed[name], plain[name], err_msg=name)
    assert {"client_return", "eval_return_unpruned"} <= set(diagnosed) - set(plain)


def test_diagnostics_of_a_sparse_round_stay_in_their_ranges(diagnosed_runs):
    _, m = diagnosed_runs
    for net in ("actor", "critic"):
        for name in ("mask_overlap_clients/", "mask_overlap_global/", "prune_mass/"):
            values = m[name + net]
            assert values.shape == (2, 5, 3) and np.all((values >= 0) & (values <= 1)), name + net
        # round 0 is the warm-up; then drop/grow of 30% every 3 updates moved every client's masks each round
        np.testing.assert_array_equal(m["mask_changed/" + net][:, 0], 0.0)
        assert np.all(m["mask_changed/" + net][:, 1:] > 0) and np.all(m["mask_changed/" + net] < 1)
        # the clients' own ER draws of round 0 have a union far wider than each layer's budget
        assert np.all(m["prune_mass/" + net][:, 0] > 0.05)
    assert "mask_changed/aux" in m
    learned = m["actor_step_norm_n"] > 0  # past the warm-up
    assert learned.any() and np.all(m["actor_step_norm"][learned] > 0) and np.all(m["aux_step_norm"][learned] > 0)
    assert np.all(m["q_abs_max"] >= np.abs(m["q"]))
    assert np.all(np.isfinite(m["client_return"])) and np.all(np.isfinite(m["eval_return_unpruned"]))


@pytest.mark.slow  # a program of one client of its own; the diagnostics' ranges are checked above
def test_one_clients_global_model_is_its_own_model_pruned_of_nothing():
    # one client: the aggregate is its model, and pruning it back to its own budgets keeps every weight
    config = small_config(clients=1, rounds=3, diagnose_returns=True)
    _, m, _ = run_rounds(config, 3)
    np.testing.assert_array_equal(m["client_return"], m["eval_return"])
    np.testing.assert_array_equal(m["eval_return_unpruned"], m["eval_return"])
    np.testing.assert_array_equal(m["prune_mass/actor"], 0.0)
    np.testing.assert_array_equal(m["prune_mass/critic"], 0.0)


def test_the_readme_documents_every_diagnostic():
    readme = (Path(__file__).parent.parent / "README.md").read_text()
    for name in diagnostics.DIAGNOSTICS:
        assert f"`{name}" in readme, name
