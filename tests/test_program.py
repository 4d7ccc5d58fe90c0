"""The library's entry point, `fdrl_jax.make_program`: the README's snippet runs as written, and its
program is the one `fdrl run` runs (the same metrics, bit for bit on the CPU)."""
import contextlib
import io
import json
import re
from pathlib import Path

import jax
import numpy as np
import pytest

from experiments.cli import main
from fdrl_jax import TD3Config, make_program
from tests.helpers import small_config

README = Path(__file__).resolve().parents[1] / "README.md"


def _snippet() -> str:
    section = README.read_text().split("## Using the library", 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_the_readme_snippet_runs_and_matches_fdrl_run(tmp_path, capsys):
    scope: dict = {}
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        exec(_snippet(), scope)  # as written in the README
    program, metrics = scope["program"], scope["metrics"]
    assert [line.split()[0] for line in printed.getvalue().splitlines()] == ["0", "2"]
    assert metrics["eval_return"].shape == (2, 2, 3) and np.isfinite(metrics["eval_return"]).all()
    # the same configuration through the command line: the same rounds, to the last bit
    c = program.config
    assert main(["run", "--task", c.task, "--method", "Ours+QAvg", "--clients", "3", "--seeds", "2", "--rounds", "4",
                 "--chunk-rounds", "2", "--out", str(tmp_path), "--name", "cli", "--no-progress"]) == 0
    rows = [json.loads(line) for line in (tmp_path / "cli" / "metrics.jsonl").read_text().splitlines()]
    last = {r["seed"]: r["eval_return_clients"] for r in rows if r["round"] == 3}
    np.testing.assert_array_equal(np.asarray([last[0], last[1]], np.float32), np.asarray(metrics["eval_return"][:, 1]))


@pytest.mark.slow  # the README's snippet (above) runs the same parts through the program's chunk
def test_the_programs_pure_parts_compose_into_the_same_rounds():
    # one run's run_init and run_round, jitted by the caller: the rounds that the program's chunk runs
    config = small_config(method="Ours+QAvg", seeds=1, clients=2, rounds=2, chunk_rounds=2, local_steps=5,
                          td3=TD3Config(hidden=8, batch_size=4, warmup_steps=3))
    program = make_program(config)
    state, own = jax.jit(program.run_init)(program.init_args[0][0]), []
    for r in range(2):
        state, metrics = jax.jit(program.run_round)(state, r)
        own.append(metrics["eval_return"])
    assert state.clients.agent.actor.masks is not None and own[0].shape == (program.config.clients,)
    _, chunked = program.chunk(program.init(*program.init_args), 0)
    # the chunk's one flat runs x clients vmap against one run's clients vmap: float rounding apart
    np.testing.assert_allclose(np.stack(own), chunked["eval_return"][0], rtol=1e-5, atol=1e-4)
