"""fdrl_jax's Flower app deployed for real: a SuperLink and two SuperNodes as processes on loopback, and
`flwr run` of three rounds of Ours+QAvg on Pendulum. The global model it ends with is the compiled
program's own; a SuperNode killed mid-run stops the run with a line naming it, within the reply timeout,
and the run continued from its out folder (`resume = true`) once the node is back ends with the
program's global model."""
import json
import time

import jax
import numpy as np
import pytest

pytest.importorskip("flwr", reason="the Flower app needs the flower extra: pip install -e '.[flower]'")

from experiments.flower_local import LocalFederation  # noqa: E402
from fdrl_jax import make_program  # noqa: E402
from fdrl_jax.flower.codec import decode  # noqa: E402
from fdrl_jax.flower.roles import make_server_role  # noqa: E402
from tests.helpers import key_data  # noqa: E402

FLAGS = ("--task pendulum --method Ours+QAvg --clients 2 --local-steps 12 --td3.hidden 8 --td3.batch-size 8 "
         "--td3.warmup-steps 6 --sparse.topology-interval 6")

pytestmark = pytest.mark.slow


def _program_server(flags: str):
    from experiments.cli import run_config

    config = run_config(flags.split())
    program = make_program(config.replace(seeds=1))
    state = jax.jit(program.run_init)(program.init_args[0][0])
    for r in range(config.rounds):
        state, _ = jax.jit(program.run_round)(state, r)
    return config, state.server


def test_three_rounds_through_flower_give_the_programs_global_model_and_a_lost_node_is_named(tmp_path):
    flags = f"{FLAGS} --rounds 3"
    with LocalFederation(2, tmp_path, env={"FDRL_COMPILE_CACHE": str(tmp_path / "xla")}) as fed:
        done = fed.run({"flags": flags, "out": str(tmp_path / "out"), "reply-timeout": 300})
        assert done.returncode == 0, done.output[-3000:]
        rows = [json.loads(line) for line in (tmp_path / "out" / "metrics.jsonl").read_text().splitlines()]
        assert [r["round"] for r in rows] == [0, 1, 2] and all(len(r["eval_return"]) == 2 for r in rows)
        assert json.loads((tmp_path / "out" / "status.json").read_text()) == {"status": "finished", "rounds": 3}
        assert all(r["upload_bytes_sent"][0] < r["upload_bytes_dense"][0] for r in rows)  # sparse under ST
        config, expected = _program_server(flags)
        saved = dict(np.load(tmp_path / "out" / "global.npz"))
        role = make_server_role(config)
        server = decode({n[len("server/"):]: a for n, a in saved.items() if n.startswith("server/")}, role.server_like)
        # the clients' updates ran one by one there and vmapped together here: float rounding apart
        for ours, theirs in zip(jax.tree.leaves(key_data(server)), jax.tree.leaves(key_data(expected))):
            np.testing.assert_allclose(np.asarray(ours), np.asarray(theirs), rtol=1e-5, atol=1e-6)

        # a longer run, one SuperNode killed once round 1 is recorded (as round 2 ends; round 3 is under way):
        # the run ends and says who is lost
        out = tmp_path / "lost"
        import threading

        killed = fed.node_id(1)  # the server numbers the clients by node ID, so find which client it is

        def kill_after_first_round():
            while not (out / "metrics.jsonl").exists() or not (out / "metrics.jsonl").read_text().strip():
                time.sleep(0.5)
            fed.kill_node(1)

        killer = threading.Thread(target=kill_after_first_round, daemon=True)
        killer.start()
        kept = str(tmp_path / "kept")  # where each client keeps its state after every message (one machine here)
        lost = fed.run({"flags": f"{FLAGS} --rounds 8", "out": str(out), "reply-timeout": 150, "client-state": kept},
                       timeout_s=600)
        killer.join(timeout=1)
        # the SuperLink answers for a node that stopped beating ("Node Unavailable"), or the reply timeout ends
        status = json.loads((out / "status.json").read_text())
        assert status["status"] == "failed" and status["error"].startswith("round 3: "), status
        assert killed is not None and f"(node {killed})" in status["error"], status
        assert f"fdrl flower: error: {status['error']}" in lost.output
        assert len((out / "metrics.jsonl").read_text().splitlines()) == 1  # round 1 as it finished
        assert lost.seconds < 400

        # continued (resume = true) once the machine is back: the server resends the round it had not
        # committed, both clients restore what they kept, and the run ends with the program's global model
        fed.restart_node(1)
        done = fed.run({"flags": f"{FLAGS} --rounds 8", "out": str(out), "reply-timeout": 300, "resume": True,
                        "client-state": kept}, timeout_s=900)
        assert done.returncode == 0, done.output[-3000:]
        assert "resume: continuing the run in" in done.output and "had no state" not in done.output
        rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
        assert [r["round"] for r in rows] == list(range(8))
        config, expected = _program_server(f"{FLAGS} --rounds 8")
        saved = dict(np.load(out / "global.npz"))
        server = decode({n[len("server/"):]: a for n, a in saved.items() if n.startswith("server/")},
                        make_server_role(config).server_like)
        for ours, theirs in zip(jax.tree.leaves(key_data(server)), jax.tree.leaves(key_data(expected))):
            np.testing.assert_allclose(np.asarray(ours), np.asarray(theirs), rtol=1e-5, atol=1e-6)
