"""Clients sharded over fake CPU devices give the metrics of one device (fdrl_jax/sharding.py)."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from experiments.cli import main
from experiments.cells import Cell
from experiments.runner import run_group
from tests.helpers import TINY, TINY_ARGV, small_config

ROOT = Path(__file__).resolve().parents[1]


def _fake_devices(n: int) -> dict:
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={n}".strip()
    env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu")
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


# Ours+QAvg: averaging, top-k pruning and AM over 1 (the sharded path, bit-equal), 2, 4 and 8 devices (down
# to one client each), and FRD's distillation of a sharded set of clients: each count a program of its own,
# in the slow tier. The fast tier compares TINY's QAvg over 2 devices with one device (the sharded resume
# test below); FRD over two processes (test_two_processes_over_loopback_equal_one_process) and the bench of
# the sharded path are the slow tier's: three processes compiling at once on CI's two cores.
@pytest.mark.slow
@pytest.mark.parametrize("method,counts", [("Ours+QAvg", "1,2,4,8"), ("FRD", "1,2,4,8")])
def test_sharded_over_devices_matches_one_device_for_fedavg_and_distillation(method, counts):
    done = subprocess.run([sys.executable, str(ROOT / "tests" / "sharded_check.py"), counts, method],
                          env=_fake_devices(8), capture_output=True, text=True, timeout=1200)
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])
    for name, r in result.items():
        devices = int(name.split("/")[1])
        # the mean over clients sums in another order once split: equal to float32 rounding, not bit for bit
        assert r["worst_rel"] < 1e-5, (name, r)
        assert r["all_reduce"] == (devices > 1), (name, r)  # aggregation became a cross-device reduction
        assert r["clients_share"] == pytest.approx(1 / devices), (name, r)  # per-device memory 1/devices
    assert set(result) == {f"{method}/{n}" for n in counts.split(",")}
    if "1" in counts.split(","):
        assert result[f"{method}/1"]["bit_equal"]


def test_clients_must_divide_over_devices(tmp_path, capsys):
    argv = ["run", "--clients", "3", "--devices", "2", "--rounds", "1", "--local-steps", "4", "--no-progress",
            "--out", str(tmp_path)]
    assert main(argv) == 2  # this process has one device: asking for two is the error
    assert "devices: got 2; this job sees 1 device(s)" in capsys.readouterr().err
    # TINY's 2 clients on 3 devices; the run that follows is the sharded resume test's program
    code = ("from experiments.cli import main; import sys; sys.exit(main(['run', '--devices', '3', "
            f"*{TINY_ARGV!r}, '--no-progress', '--out', {str(tmp_path)!r}]))")
    done = subprocess.run([sys.executable, "-c", code], env=_fake_devices(3), capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 2 and "clients: got 2, which does not divide over 3 devices" in done.stderr
    assert not any(tmp_path.iterdir())  # nothing was written
    # without --devices: the most devices that divide 2 clients evenly, here 2 of the 3
    done = subprocess.run([sys.executable, "-c", code.replace("'--devices', '3', ", "")], env=_fake_devices(3),
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    assert json.loads(next(tmp_path.glob("*/summary.json")).read_text())["devices"] == 2


@pytest.mark.slow
def test_bench_times_the_sharded_path_beside_the_unsharded_one(tmp_path):
    out = tmp_path / "bench.json"
    # the FLOP model compiles every piece of the update; it is the same with or without sharding, and its
    # own tests are in test_experiments.py. Sharding places the clients whatever their method: plain QAvg.
    code = ("from experiments import bench; bench.update_cost = lambda *a: {'flops': 1.0, 'bytes': 1.0}; "
            "from experiments.cli import main; import sys; sys.exit(main(['bench', '--method', 'QAvg', '--clients', "
            "'2', '--steps', '2', '--repeats', '1', '--hidden', '8', '--batch-size', '4', '--devices', '2', "
            f"'--out', {str(out)!r}]))")
    done = subprocess.run([sys.executable, "-c", code], env=_fake_devices(2), capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    alone, sharded = json.loads(out.read_text())
    assert (sharded["devices"], alone["devices"]) == (2, None) and sharded["finite"] and alone["finite"]
    assert sharded["x_unsharded_time"] == pytest.approx(alone["client_updates_per_s"]
                                                        / sharded["client_updates_per_s"])


@pytest.mark.parametrize("argv,message", [
    (["--num-processes", "2"], "--num-processes and --process-id need --coordinator"),
    (["--coordinator", "localhost:1234"], "needs --num-processes and --process-id"),
    (["--coordinator", "localhost:1234", "--num-processes", "2", "--process-id", "2"], "process_id: got 2"),
])
def test_multi_host_flags_are_checked(tmp_path, capsys, argv, message):
    assert main(["run", "--rounds", "1", "--out", str(tmp_path), *argv]) == 2
    assert message in capsys.readouterr().err


@pytest.mark.slow
def test_two_processes_over_loopback_equal_one_process(tmp_path):
    import socket


    with socket.socket() as s:
        s.bind(("localhost", 0))
        port = s.getsockname()[1]
    argv = [sys.executable, "-m", "experiments.cli", "run", "--method", "FRD", "--clients", "2", "--rounds", "2",
            "--local-steps", "10", "--td3.hidden", "16", "--td3.batch-size", "8", "--td3.warmup-steps", "5",
            "--no-progress", "--out", str(tmp_path)]
    hosts = [subprocess.Popen(argv + ["--name", "two", "--coordinator", f"localhost:{port}", "--num-processes", "2",
                                      "--process-id", str(i)], env=_fake_devices(1), cwd=ROOT,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in range(2)]
    outs = [h.communicate(timeout=600) for h in hosts]
    assert [h.returncode for h in hosts] == [0, 0], outs[0][1][-2000:] + outs[1][1][-2000:]
    assert "final return" in outs[0][0] and "final return" not in outs[1][0]  # process 0 alone reports
    one = subprocess.run(argv + ["--name", "one"], env=_fake_devices(1), cwd=ROOT, capture_output=True, timeout=600)
    assert one.returncode == 0
    rows = lambda name: [json.loads(line) for line in (tmp_path / name / "metrics.jsonl").read_text().splitlines()]
    two, single = rows("two"), rows("one")
    assert len(two) == len(single) == 2  # written once, by process 0
    for a, b in zip(two, single):
        for k in ("eval_return", "critic_loss", "actor_loss", "q"):
            np.testing.assert_allclose(a[k], b[k], rtol=1e-5, err_msg=k)


RESUME_SHARDED = """
import json, sys
import jax
from experiments import restore
from experiments.cells import Cell, Interrupted
from experiments.runner import run_group
from tests.helpers import TINY, small_config

out = sys.argv[1]
config = small_config(**TINY)
group = [Cell("a", config), Cell("b", config.replace(seed=1))]
run_group(group, out + "/full", progress=False, devices=2)

def interrupt(done):
    if done == 2:
        raise KeyboardInterrupt

try:
    run_group(group, out + "/cut", progress=False, on_chunk=interrupt, devices=2)
except Interrupted:
    pass
placed, restore_runs = [], restore.restore_runs

def spy(*args, **kw):
    state = restore_runs(*args, **kw)
    placed.extend({len(x.sharding.device_set) for x in jax.tree.leaves(state)})
    return state

restore.restore_runs = spy
resumed = run_group(group, out + "/cut", progress=False, resume=True, devices=2)
rows = lambda cell, run: open(f"{out}/{run}/{cell}/metrics.jsonl").read()
print(json.dumps({"equal": [rows(c, "cut") == rows(c, "full") for c in "ab"], "devices": sorted(set(placed)),
                  "resumed_at": [r["resumed_at_round"] for r in resumed]}))
"""


def test_a_sharded_group_resumes_onto_its_devices_and_equals_the_uninterrupted_run(tmp_path):
    """Over 2 devices: resumed = uninterrupted, bit for bit; and the same as this 1-device process runs the
    group (the program of test_experiments.py's resume test), to float32 rounding."""
    done = subprocess.run([sys.executable, "-c", RESUME_SHARDED, str(tmp_path)], env=_fake_devices(2),
                          capture_output=True, text=True, timeout=900, cwd=ROOT)
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result == {"equal": [True, True], "devices": [2], "resumed_at": [2, 2]}
    config = small_config(**TINY)
    run_group([Cell("a", config), Cell("b", config.replace(seed=1))], tmp_path / "one", progress=False)
    rows = lambda run, cell: [json.loads(line) for line in (tmp_path / run / cell / "metrics.jsonl").read_text().splitlines()]
    for cell in "ab":
        sharded, one = rows("full", cell), rows("one", cell)
        assert len(sharded) == len(one) == 8  # 4 rounds x 2 seeds
        for a, b in zip(sharded, one):  # the mean over clients sums in another order once split
            for k in ("eval_return", "critic_loss", "actor_loss", "q"):
                np.testing.assert_allclose(a[k], b[k], rtol=1e-5, atol=1e-5, err_msg=k)
