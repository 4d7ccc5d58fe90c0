"""The experiment layer: presets, grid validation, batching, resume, NaN handling, skip and reports."""
import contextlib
import dataclasses
import json
import os
import shutil
import signal

import envs
import numpy as np
import pytest
from rich.console import Console

from envs.host import ReplayMismatch
from experiments import device_memory, group_run, planning, runner
from experiments.cli import main, run_config
from experiments.grid import load_grid
from experiments.presets import table_cells
from experiments.cells import Cell, Interrupted, RunError
from experiments.folder_lock import locked
from experiments.reuse import reuse_finished
from experiments.runner import run_cells, run_group
from experiments.run_folder import safe_name
from fdrl_jax.config import ConfigError, TD3Config
from tests.helpers import TINY, TINY_ARGV, small_config, tiny_grid


def with_init(plan, init):
    """`plan` with its program's init replaced."""
    return plan._replace(program=plan.program._replace(init=init))


def _rows(folder):
    return [json.loads(line) for line in (folder / "metrics.jsonl").read_text().splitlines()]


# The same configuration run in another shape (runs batched or not, rounds per call) reduces the losses
# and the update's statistics over its batches in another order, which the tests' CPU code generator
# (conftest.py) rounds an ulp apart on some CPUs; the trained models are the same bits, and so is what
# they return.
def assert_same_rows(got: list[dict], want: list[dict]):
    """metrics.jsonl rows equal: the returns and the counts bit for bit, the rest to float32 rounding."""
    assert [sorted(r) for r in got] == [sorted(r) for r in want]
    for g, w in zip(got, want):
        for k in g:
            if k.startswith("eval_return") or k in ("round", "seed") or "bytes" in k:
                assert g[k] == w[k], (k, g["round"], g["seed"])
            else:
                np.testing.assert_allclose(g[k], w[k], rtol=1e-6, err_msg=k)


def test_presets_cover_the_papers_tables_with_its_numbers():
    t1 = table_cells(1)
    assert len(t1) == 5 * 3 * 6 and all(c.config.seeds == 5 for c in t1)
    # a round of 10,000 steps per call (a stop request waits for the call), CartPole's 20 steps ten at once
    assert {c.config.chunk_rounds for c in t1} == {1} and table_cells(2, only=["cartpole"])[0].config.chunk_rounds == 10
    cell = next(c for c in t1 if c.name == "t1-hopper-ours+afedpg-obs_noise3")
    assert cell.config.env.obs_noise == 3.0 and cell.config.local_steps is None and cell.config.rounds == 100
    assert cell.config.method == "afedpg" and cell.config.st and cell.config.am
    assert cell.spec.paper == (1670.02, 986.72)
    t4 = table_cells(4, only=["pendulum-ours+fedkl"])
    assert [c.config.sparse.sparsity for c in t4] == [0.5, 0.7, 0.9]
    assert [c.spec.paper for c in t4] == [(-302.61, 171.84), (-311.28, 180.6), (-358.58, 182.84)]
    t5 = table_cells(5, scale=0.1, only=["cartpole-sccd-clients15"])
    assert len(t5) == 1 and t5[0].config.clients == 15 and t5[0].config.rounds == 50  # 500 x 0.1
    # the warm-up stays whole within a tenth of the shortened run, else shrinks with the rounds
    assert t5[0].config.td3.warmup_steps == 100  # 50 rounds x 20 steps: 1,000 would be all of it
    cheetah = table_cells(1, scale=0.2, only=["t1-halfcheetah-qavg-obs_noise0"])[0].config
    assert (cheetah.rounds, cheetah.td3.warmup_steps) == (20, 10_000)  # 10,000 of 200,000 steps
    assert table_cells(1, scale=0.04, only=["t1-hopper-qavg-obs_noise0"])[0].config.td3.warmup_steps == 4_000
    assert table_cells(2, scale=0.2, only=["t2-pendulum-sccd"])[0].config.td3.warmup_steps == 200  # 1,000 x 0.2
    assert {len(table_cells(n)) for n in (2, 3)} == {24, 12}
    with pytest.raises(ConfigError, match="only: no cell of table 3 matches 'hopper'"):
        table_cells(3, only=["hopper"])


@pytest.mark.parametrize("body,needle", [
    ('[base]\nclients = "five"', "clients: got 'five'; expected int"),
    ('[base]\nbogus = 1', "bogus: unknown field; allowed:"),
    ('[base.td3]\nhiden = 8', "td3.hiden: unknown field; allowed: actor_lr,"),
    ('[grid]\n"env.obs_noise" = [0.0, -1.0]', "env.obs_noise: got -1.0; must be >= 0"),
    ('[grid]\nmethod = "QAvg"', "grid.method: got 'QAvg'; expected a non-empty list"),
    ('[base]\ntask = ', "is not valid TOML"),
    ('[extra]\na = 1', "grid.extra: unknown top-level key"),
])
def test_bad_grid_files_exit_2_with_one_line_and_write_nothing(tmp_path, capsys, body, needle):
    grid = tmp_path / "g.toml"
    grid.write_text(body)
    out = tmp_path / "out"
    assert main(["grid", str(grid), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and needle in err, err
    assert not out.exists()


def test_bad_table_arguments_exit_2(capsys, tmp_path):
    assert main(["table", "6", "--out", str(tmp_path / "t")]) == 2
    assert "table: got 6; allowed: 1, 2, 3, 4, 5" in capsys.readouterr().err
    assert main(["table", "3", "--scale", "2", "--out", str(tmp_path / "t")]) == 2
    assert "scale: got 2.0; must be in (0, 1]" in capsys.readouterr().err
    assert not (tmp_path / "t").exists()


def test_force_and_resume_together_are_refused_before_anything_is_written(tmp_path):
    for run in (run_group, run_cells):
        with pytest.raises(RunError, match=r"^force and resume: choose one"):
            run([Cell("r", small_config(**TINY))], tmp_path / "out", progress=False, force=True, resume=True)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("n_cells", [1, pytest.param(2, marks=pytest.mark.slow)])  # 2: two cells, one program
def test_resumed_run_equals_the_uninterrupted_one_exactly(tmp_path, monkeypatch, n_cells):
    config = small_config(**TINY)
    group = [Cell(name, config.replace(seed=i)) for i, name in enumerate("ab"[:n_cells])]  # one program
    full = run_group(group, tmp_path / "full", progress=False)
    stop = int(np.random.default_rng(7).integers(1, config.rounds))  # a random round before the end

    def interrupt(done):
        if done == stop:
            raise KeyboardInterrupt

    with pytest.raises(Interrupted, match=f"after round {stop}; checkpoint saved"):
        run_group(group, tmp_path / "cut", progress=False, on_chunk=interrupt)  # Ctrl-C saves anyway
    for cell in group:
        assert len(_rows(tmp_path / "cut" / cell.name)) == stop * config.seeds
        assert not (tmp_path / "cut" / cell.name / "summary.json").exists()
    with pytest.raises(RunError, match="holds an unfinished run; pass --resume"):
        run_group(group, tmp_path / "cut", progress=False)

    if n_cells == 1:  # a host task's environment that its replay cannot make again: refused, nothing changed
        def cannot(self, tree):
            raise ReplayMismatch("pendulum: 1 of 2 environments replayed ... do not give the observations recorded")

        before = _tree_bytes(tmp_path / "cut")
        with monkeypatch.context() as m:
            m.setattr(envs.DynamicEnv, "reattach", cannot)
            with pytest.raises(RunError, match=r"^--resume: a cannot continue exactly: pendulum: 1 of 2 .*; --force"):
                run_group(group, tmp_path / "cut", progress=False, resume=True)
        assert _tree_bytes(tmp_path / "cut") == before

    # the state is restored straight from the checkpoints: building a fresh one first held it twice
    def no_init(*args, **kw):
        raise AssertionError("--resume built an initial state before restoring")

    planned = planning.plan_group
    monkeypatch.setattr(planning, "plan_group", lambda *a, **kw: with_init(planned(*a, **kw), no_init))
    resumed = run_group(group, tmp_path / "cut", progress=False, resume=True, checkpoint_every=100)
    for cell, r, f in zip(group, resumed, full):
        assert r["resumed_at_round"] == stop
        # every metric of every round, bit-equal
        assert _rows(tmp_path / "cut" / cell.name) == _rows(tmp_path / "full" / cell.name)
        assert r["final_return_seeds"] == f["final_return_seeds"]
    if n_cells == 2:
        assert full[0]["final_return_seeds"] != full[1]["final_return_seeds"]  # the cells' states were not mixed


@pytest.mark.parametrize("name,folder", [("ours/pendulum", "ours%2Fpendulum"), ("..", "%2E%2E"), (".", "%2E"),
                                         ("../x", "%2E%2E%2Fx"), (".hidden", "%2Ehidden"), ("a..b", "a..b"),
                                         ("ä", "ä"), ("a b", "a%20b"), ("50%", "50%25"), ("a_b", "a_b")])
def test_a_run_name_is_one_visible_folder_under_out(name, folder):
    from experiments.run_folder import safe_name

    assert safe_name(name) == folder


def test_distinct_run_names_never_share_a_folder():
    from experiments.run_folder import safe_name

    names = ["ä", "ö", "_", "%", "%25", "a/b", "a_b", "a%2Fb", ".x", "%2Ex", "..", "_.", "a b", "a\tb", "\x00", "\u00e9", "e\u0301"]
    assert len({safe_name(n) for n in names}) == len(set(names))


def _full_and_cut(config, tmp_path, rounds: int) -> dict:
    """The summary of run r of `config` uninterrupted (in tmp_path/full), and r cut after `rounds` rounds
    with a checkpoint each round (in tmp_path)."""
    full = run_group([Cell("r", config)], tmp_path / "full", progress=False)[0]

    def interrupt(done):
        if done == rounds:
            raise KeyboardInterrupt

    with pytest.raises(Interrupted):
        run_group([Cell("r", config)], tmp_path, progress=False, checkpoint_every=1, on_chunk=interrupt)
    return full


def test_a_stop_request_in_the_last_round_finishes_the_run_then_stops(tmp_path):
    """A scheduler's SIGTERM during the last chunk: nothing is left to save for later, so the run is
    summarised as a finished one, and only then does the stop request end the call."""
    config = small_config(**TINY)
    full = run_group([Cell("r", config)], tmp_path / "full", progress=False)[0]

    def terminate(done):
        if done == config.rounds:
            os.kill(os.getpid(), signal.SIGTERM)

    with pytest.raises(Interrupted, match=r"stopped in the last round of r, which is finished and summarised") as e:
        run_group([Cell("r", config)], tmp_path, progress=False, on_chunk=terminate)
    assert e.value.signum == signal.SIGTERM
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert summary["final_return_seeds"] == full["final_return_seeds"]
    assert _rows(tmp_path / "r") == _rows(tmp_path / "full" / "r")
    again = run_group([Cell("r", config)], tmp_path, progress=False, resume=True)[0]  # finished: skipped
    assert again["final_return_seeds"] == full["final_return_seeds"] and again.get("resumed_at_round") is None


def test_a_run_resumes_exactly_in_chunks_of_another_length(tmp_path):
    """How the rounds are cut into calls is not what they compute: a run cut after round 1 in chunks of
    one round resumes in chunks of three, to the same numbers."""
    from experiments.run_folder import same_config
    from fdrl_jax.config import Config

    config = small_config(**TINY)
    full = _full_and_cut(config, tmp_path, 1)
    resumed = run_group([Cell("r", config.replace(chunk_rounds=3))], tmp_path, progress=False, resume=True)[0]
    assert resumed["resumed_at_round"] == 1 and resumed["final_return_seeds"] == full["final_return_seeds"]
    assert_same_rows(_rows(tmp_path / "r"), _rows(tmp_path / "full" / "r"))
    defaults = Config().to_dict()
    assert same_config({"rounds": 4, "chunk_rounds": 1}, {"rounds": 4, "chunk_rounds": 3}, defaults)
    assert not same_config({"td3": {"chunk_rounds": 1}}, {"td3": {"chunk_rounds": 3}}, defaults)  # top level only


@pytest.mark.filterwarnings("error::pytest.PytestUnraisableExceptionWarning")  # orbax's stray callbacks: none
def test_damaged_checkpoint_falls_back_to_the_one_before_and_force_removes_old_ones(tmp_path, capsys):
    config = small_config(**TINY)
    full = _full_and_cut(config, tmp_path, 3)
    kept = tmp_path / "r" / "checkpoint"
    assert sorted(p.name for p in kept.iterdir() if p.name.isdigit()) == ["2", "3"]
    for blob in (kept / "3").rglob("*"):
        if blob.is_file() and blob.parent.name == "d":  # the arrays' data: a disk fault, a copy cut short
            blob.write_bytes(b"\0" * 8)
    capsys.readouterr()
    resumed = run_group([Cell("r", config)], tmp_path, progress=False, resume=True)[0]
    assert "the checkpoint of r at round 3 cannot be read" in capsys.readouterr().out
    assert resumed["resumed_at_round"] == 2
    assert _rows(tmp_path / "r") == _rows(tmp_path / "full" / "r")
    assert resumed["final_return_seeds"] == full["final_return_seeds"]

    steps = sorted((p.name for p in kept.iterdir() if p.name.isdigit()), reverse=True)
    for blob in kept.rglob("*"):  # now none is readable: an error, and nothing is deleted
        if blob.is_file() and blob.parent.name == "d":
            blob.write_bytes(b"\0" * 8)
    (tmp_path / "r" / "summary.json").unlink()
    before = _tree_bytes(tmp_path / "r")
    with pytest.raises(RunError, match=rf"--resume: no checkpoint of r can be read \(rounds {', '.join(steps)}; why"):
        run_group([Cell("r", config)], tmp_path, progress=False, resume=True)
    assert _tree_bytes(tmp_path / "r") == before

    run_group([Cell("r", config)], tmp_path, progress=False, force=True)  # started over, no checkpoints asked
    assert not kept.exists()


@pytest.mark.parametrize("fails", ["init", "resume"])
def test_checkpoint_managers_are_closed_when_the_run_fails_before_its_first_round(tmp_path, monkeypatch, fails):
    from experiments import checkpoint

    made = []

    class Counted(checkpoint.Checkpoints):
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            self.closed = False
            made.append(self)

        def close(self):
            self.closed = True
            super().close()

    config = small_config(**TINY)
    group = [Cell("a", config), Cell("b", config.replace(seed=1))]
    if fails == "resume":  # checkpoints of different rounds: "share no round"
        for cell, stop in zip(group, (1, 2)):
            with pytest.raises(Interrupted):
                run_group([cell], tmp_path, progress=False, on_chunk=lambda done, s=stop: _stop_at(done, s))
    else:  # the initial state does not fit on the device
        def no_memory(*args):
            raise RunError("out of memory")

        planned = planning.plan_group
        monkeypatch.setattr(planning, "plan_group", lambda *a, **kw: with_init(planned(*a, **kw), no_memory))
    monkeypatch.setattr(group_run, "Checkpoints", Counted)
    with pytest.raises(RunError, match="share no round" if fails == "resume" else "out of memory"):
        run_group(group, tmp_path, progress=False, resume=fails == "resume", checkpoint_every=1)
    assert len(made) == 2 and all(ck.closed for ck in made)


def _stop_at(done, stop):
    if done == stop:
        raise KeyboardInterrupt


def test_non_finite_loss_stops_its_group_names_it_and_keeps_the_rest(tmp_path):
    good = small_config(**TINY)
    # learning starts in round 3 (warm-up 12 steps at 5 a round); lr 1e38 overflows the first update
    bad = small_config(**{**TINY, "td3": TD3Config(hidden=8, batch_size=4, warmup_steps=12, actor_lr=1e38,
                                                   critic_lr=1e38)})
    first = run_group([Cell("good", good)], tmp_path, progress=False)[0]
    summaries, errors = run_cells([Cell("bad", bad), Cell("good", good)], tmp_path, progress=False, checkpoint_every=1)
    assert len(errors) == 1 and errors[0].code == 3
    assert "bad seed 0: non-finite" in str(errors[0]) and "at round 3, client 0" in str(errors[0])
    assert "last good checkpoint: round 2" in str(errors[0])
    assert sorted(p.name for p in (tmp_path / "bad" / "checkpoint").iterdir() if p.name.isdigit()) == ["1", "2"]
    assert len(_rows(tmp_path / "bad")) == 2 * bad.seeds  # the rounds before the failure
    assert summaries == [first]  # the finished cell was skipped, untouched


def test_grid_batches_noise_levels_skips_finished_cells_and_reports(tmp_path, capsys):
    grid = tmp_path / "g.toml"
    grid.write_text(tiny_grid("g"))
    cells = load_grid(grid)
    assert [c.name for c in cells] == ["g-pendulum-qavg-env.obs_noise0.0", "g-pendulum-qavg-env.obs_noise1.0",
                                       "g-pendulum-st+qavg-env.obs_noise0.0", "g-pendulum-st+qavg-env.obs_noise1.0"]
    out = tmp_path / "out"
    assert main(["grid", str(grid), "--out", str(out), "--no-progress", "--report"]) == 0
    meta = json.loads((out / cells[1].name / "config.json").read_text())
    assert meta["batched_with"] == [cells[0].name, cells[1].name]  # two noise levels, one compiled program
    run_group([Cell("alone", cells[0].config)], tmp_path / "alone", progress=False)
    assert_same_rows(_rows(out / cells[0].name), _rows(tmp_path / "alone" / "alone"))  # batched = alone
    report = (out / "report.md").read_text()
    assert "| QAvg (env.obs_noise=1.0) |" in report and "| ST+QAvg (env.obs_noise=0.0) |" in report
    assert len((out / "report.csv").read_text().splitlines()) == 5
    assert (out / "curves-runs-pendulum.png").stat().st_size > 10_000
    # one figure per diagnostic the runs recorded: ST's only where ST ran, the learner's for both
    st_row = json.loads((out / cells[2].name / "metrics.jsonl").read_text().splitlines()[-1])
    plain_row = json.loads((out / cells[0].name / "metrics.jsonl").read_text().splitlines()[-1])
    assert "mask_overlap_global/actor" in st_row and "mask_overlap_global/actor" not in plain_row
    assert plain_row["q_abs_max"] >= abs(plain_row["q"]) and plain_row["actor_step_norm"] > 0
    for name in ("q_abs_max", "actor_step_norm", "mask_overlap_global-actor", "prune_mass-critic"):
        assert (out / f"diag-{name}-runs-pendulum.png").stat().st_size > 10_000, name
    assert not (out / "diag-aux_step_norm-runs-pendulum.png").exists()  # no AM run
    before = (out / cells[0].name / "summary.json").read_text()
    capsys.readouterr()
    assert main(["grid", str(grid), "--out", str(out), "--no-progress"]) == 0
    assert capsys.readouterr().out.count("skip ") == 4
    assert (out / cells[0].name / "summary.json").read_text() == before
    assert main(["report", str(tmp_path / "nothing")]) == 2
    (out / cells[2].name / "summary.json").write_text("{trunc")  # a damaged run folder: one line, nothing lost
    capsys.readouterr()
    assert main(["report", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"{out / cells[2].name} is not a run folder written by fdrl (summary.json: JSONDecodeError" in err and err.count("\n") == 1
    assert (out / "report.md").read_text() == report


def test_reuse_copies_a_finished_run_of_the_same_configuration_and_leaves_started_folders(tmp_path, capsys):
    source, out = tmp_path / "t2", tmp_path / "t4"
    assert main(["run", *TINY_ARGV, "--name", "src", "--out", str(source), "--no-progress"]) == 0
    grid = tmp_path / "h.toml"
    grid.write_text(tiny_grid("h").replace('method = ["QAvg", "ST+QAvg"]\n"env.obs_noise" = [0.0, 1.0]',
                                          'method = ["QAvg"]\nseed = [0, 1]'))
    same, other = load_grid(grid)  # seed 0 is TINY's run; seed 1 is not
    for argv, why in ((["--reuse", str(source / "src")], "is one run's folder"),
                      (["--reuse", str(tmp_path / "none")], "is not a folder"),
                      (["--reuse", str(source), "--force"], "force and reuse: choose one")):
        with pytest.raises(SystemExit) if "folder" in why else contextlib.nullcontext():  # argparse's, or ours
            assert main(["grid", str(grid), "--out", str(out), "--no-progress", *argv]) == 2
        err = capsys.readouterr().err
        assert why in err and err.count("\n") == 1 and not (out / same.name).exists()
    (out / f".{same.name}.reuse.tmp").mkdir(parents=True)  # what a copy killed half-way leaves
    (out / f".{same.name}.reuse.tmp" / "config.json").write_text("{trunc")
    assert main(["grid", str(grid), "--out", str(out), "--no-progress", "--reuse", str(source), "--report"]) == 0
    assert f"reuse {same.name}: the finished run {source / 'src'}" in capsys.readouterr().out
    assert _rows(out / same.name) == _rows(source / "src") and _rows(out / other.name) != _rows(source / "src")
    meta = json.loads((out / same.name / "config.json").read_text())
    summary = json.loads((out / same.name / "summary.json").read_text())
    assert meta["name"] == same.name and meta["cell"]["setting"] == "seed=0" and meta["batched_with"] == ["src"]
    assert meta["reused_from"] == summary["reused_from"] == str(source / "src")
    assert summary["run_dir"] == str(out / same.name) and not (out / same.name / "checkpoint").exists()
    report = (out / "report.md").read_text()
    assert "| QAvg (seed=0) |" in report  # the hidden leftover is no run
    assert f"Runs of the same configuration, copied (`--reuse`): QAvg (seed=0) on pendulum ({source / 'src'})." in report
    assert main(["grid", str(grid), "--out", str(out), "--no-progress", "--reuse", str(source)]) == 0
    assert capsys.readouterr().out.count("skip ") == 2
    # a folder holding what a rerun would lose is never replaced: its run is the planner's to continue
    started = tmp_path / "t5" / safe_name(same.name)
    started.mkdir(parents=True)
    shutil.copyfile(source / "src" / "config.json", started / "config.json")
    (started / "metrics.jsonl").write_text((source / "src" / "metrics.jsonl").read_text().splitlines()[0] + "\n")
    assert reuse_finished([same], tmp_path / "t5", [source]) == [] and not (started / "summary.json").exists()
    assert reuse_finished([same], tmp_path / "t6", [source]) == [same.name]
    assert reuse_finished([same], tmp_path / "t7", [tmp_path / "t6"]) == [same.name]  # a copy's copy
    assert json.loads((tmp_path / "t7" / safe_name(same.name) / "summary.json").read_text())["reused_from"] == \
        str(source / "src")


def test_a_cell_another_process_is_writing_is_refused_in_one_line_and_left_as_it_is(tmp_path, capsys):
    out = tmp_path / "out"
    with locked(out / "src"):  # another writer: a second open file, as another process's would be
        with pytest.raises(RunError, match=rf"being written by another fdrl process \(pid {os.getpid()}\)"):
            with locked(out / "src"):
                pass
        assert main(["run", *TINY_ARGV, "--name", "src", "--out", str(out), "--no-progress"]) == 2
        err = capsys.readouterr().err
        assert f"{out / 'src'} is being written by another fdrl process" in err and err.count("\n") == 1
        assert sorted(p.name for p in (out / "src").iterdir()) == [".lock"]
    # released with its holder; the lock file left behind is not a foreign file
    assert main(["run", *TINY_ARGV, "--name", "src", "--out", str(out), "--no-progress"]) == 0
    assert (out / "src" / "summary.json").exists() and not (out / "src-1").exists()
    cell = Cell("copy", run_config(TINY_ARGV))
    plan = planning.plan_group([Cell("late", cell.config)], out)  # planned while unfinished, then finished
    assert main(["run", *TINY_ARGV, "--name", "late", "--out", str(out), "--no-progress"]) == 0
    before = (out / "late" / "metrics.jsonl").read_bytes()
    with pytest.raises(RunError, match="another fdrl process finished this run while this one was starting it"):
        group_run.run_planned_group(plan.group, out, plan=plan, force=False, resume=False, checkpoint_every=0,
                                    progress=False, tensorboard=False, console=Console(quiet=True))
    assert (out / "late" / "metrics.jsonl").read_bytes() == before
    with locked(tmp_path / "t" / "copy"):  # a copy is never made into a folder another process holds
        assert reuse_finished([cell], tmp_path / "t", [out]) == []
    assert "reuse copy: not copied" in capsys.readouterr().out
    assert reuse_finished([cell], tmp_path / "t", [out]) == ["copy"]


def test_bench_counts_updates_and_bytes_per_client(capsys):
    from experiments.bench import bench_updates

    config = small_config(method="QAvg", td3=TD3Config(hidden=8, batch_size=4, warmup_steps=3))
    row = bench_updates(config, clients=3, seeds=2, steps=6, repeats=2)
    assert row["finite"] and row["client_updates_per_s"] == pytest.approx(3 * 2 * 6 / row["median_s"])
    # buffer: capacity = steps (one round) x (obs 3 + act 1 + reward + next obs 3 + terminated) float32
    assert row["bytes_per_client"]["buffer"] == 6 * (3 + 1 + 1 + 3 + 1) * 4
    assert row["label"] == "QAvg" and row["bytes_per_client"]["optimizer"] > row["bytes_per_client"]["params"] / 2
    assert main(["bench", "--method", "nope"]) == 2
    assert "method: unknown method 'nope'" in capsys.readouterr().err


def test_bench_envs_writes_one_row_per_task_and_batch(tmp_path):
    out = tmp_path / "envs.json"
    argv = ["bench-envs", "--tasks", "pendulum,cartpole,hopper", "--batches", "2,3", "--steps", "4", "--repeats", "2",
            "--backend", "mujoco", "--out", str(out)]  # MJX's hopper: a minute of compiling; its runs are tested
    assert main(argv) == 0
    rows = json.loads(out.read_text())
    assert [(r["task"], r["backend"], r["batch"], r["steps"]) for r in rows] == [
        ("pendulum", "jax", 2, 40), ("pendulum", "jax", 3, 40), ("cartpole", "jax", 2, 40), ("cartpole", "jax", 3, 40),
        ("hopper", "mujoco", 2, 4), ("hopper", "mujoco", 3, 4)]  # classic: 10x steps
    for r in rows:
        assert r["env_steps_per_s"] == pytest.approx(r["batch"] * r["steps"] / r["median_s"])
        assert r["step_ms"] == pytest.approx(1e3 * r["median_s"] / r["steps"]) and r["compile_s"] > 0


def test_bench_envs_opens_a_host_tasks_environments_once_and_closes_them():
    from experiments.bench_envs import bench_env

    pool = envs.TASKS["lunarlander"].pool
    made, still_open = len(pool), pool.open_count()
    row = bench_env("lunarlander", 3, 4, repeats=2)
    assert len(pool) - made == 3 and pool.open_count() == still_open  # not 3 more for each of the 3 calls
    assert row["env_steps_per_s"] == pytest.approx(3 * 4 / row["median_s"])


def test_bench_reports_a_client_count_too_large_for_the_device_and_skips_larger_ones(tmp_path, capsys, monkeypatch):
    from experiments import bench

    limits = iter([None, 1])  # K = 2 fits (no limit known); K = 20 meets a 1-byte device
    monkeypatch.setattr(device_memory, "device_memory_limit", lambda: next(limits))
    # the FLOP model (test_flop_model_...) compiles every piece of the update; here it is a stand-in
    monkeypatch.setattr(bench, "update_cost", lambda config, env: {"flops": 2.0e6, "bytes": 3.0e5})
    out = tmp_path / "bench.json"
    assert main(["bench", "--method", "QAvg", "--clients", "2,20,40", "--steps", "2", "--repeats", "1", "--hidden",
                 "8", "--batch-size", "4", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "K=20    seeds=1   does not fit the device: needs " in text and "GB of device memory, 0.0 GB allowed" in text
    rows = json.loads(out.read_text())
    assert [(r["clients"], r.get("fits", True)) for r in rows] == [(2, True), (20, False)]  # 40 not tried
    assert rows[0]["client_updates_per_s"] > 0
    assert (rows[0]["flops_per_update"], rows[0]["bytes_per_update"]) == (2.0e6, 3.0e5)  # the model joined its row


def test_ctrl_c_in_bench_keeps_the_rows_measured_and_exits_130(tmp_path, capsys, monkeypatch):
    from experiments import bench

    def ctrl_c(*args, **kwargs):  # after the first row is timed and written, before its cost model
        raise KeyboardInterrupt

    monkeypatch.setattr(bench, "update_cost", ctrl_c)
    out = tmp_path / "bench.json"
    assert main(["bench", "--method", "QAvg", "--clients", "2,3", "--steps", "2", "--repeats", "1", "--hidden", "8",
                 "--batch-size", "4", "--out", str(out)]) == 130
    assert capsys.readouterr().err == f"fdrl bench: interrupted; the rows measured before it are in {out}\n"
    assert [r["clients"] for r in json.loads(out.read_text())] == [2]
    assert [p.name for p in tmp_path.iterdir()] == ["bench.json"]  # no temporary file left beside it


def test_a_host_worker_ending_in_bench_is_one_line_and_keeps_the_rows_measured(tmp_path, capsys, monkeypatch):
    from envs.host_pool import WorkerFailure
    from experiments import bench

    def ended(*args, **kwargs):
        raise WorkerFailure("MuJoCo physics worker 2 ended (exit code -9)\nmore about it")

    monkeypatch.setattr(bench, "update_cost", ended)
    out = tmp_path / "bench.json"
    assert main(["bench", "--method", "QAvg", "--clients", "2,3", "--steps", "2", "--repeats", "1", "--hidden", "8",
                 "--batch-size", "4", "--out", str(out)]) == 3
    assert capsys.readouterr().err == ("fdrl bench: error: MuJoCo physics worker 2 ended (exit code -9); the rows "
                                       f"measured before it are in {out}\n")
    assert [r["clients"] for r in json.loads(out.read_text())] == [2]


@pytest.mark.slow  # the benchmarks' FLOP model: it compiles every piece of the update
def test_flop_model_matches_hand_count_and_roofline_bound():
    from experiments.roofline import matmul_flops, roofline, update_cost

    config = small_config(method="Ours+QAvg", td3=TD3Config(hidden=64, batch_size=32, warmup_steps=3))
    cost = update_cost(config, envs.make_env("pendulum", config.env))
    hand = matmul_flops(3, 1, 64, 32)
    # XLA counts the matmuls plus the elementwise work (masks, ReLU, Adam), which is a few percent here
    for piece in ("critic", "actor"):
        assert hand[piece] <= cost["pieces"][piece]["flops"] <= 1.15 * hand[piece], piece
    # AM's meta-gradient is second order: several actor updates' worth; drop/grow only every interval
    assert cost["pieces"]["aux"]["flops"] > 2 * cost["pieces"]["actor"]["flops"]
    w = cost["weights"]
    assert w["actor"] == 0.5 and w["drop_grow"] == 1 / config.sparse.topology_interval
    assert cost["flops"] == pytest.approx(sum(w[p] * cost["pieces"][p]["flops"] for p in cost["pieces"]))
    # compulsory traffic is a floor under XLA's per-kernel operand bytes, piece by piece
    assert all(0 < v["bytes"] < v["kernel_bytes"] for p, v in cost["pieces"].items() if p != "env")
    bound = roofline({"flops": 1e9, "bytes": 1e8}, "NVIDIA H100 80GB HBM3")
    assert bound["limited_by"] == "memory" and bound["bound_updates_per_s"] == pytest.approx(3.35e12 / 1e8)
    assert roofline(cost, "cpu") is None


@pytest.mark.slow  # the benchmarks' profile of the pieces, each compiled and timed
def test_profile_times_every_piece_of_the_model_and_each_piece_does_its_work():
    import jax
    import numpy as np
    from experiments.bench_pieces import profile_pieces, profile_table
    from experiments.roofline import update_pieces

    config = small_config(method="Ours+QAvg", td3=TD3Config(hidden=16, batch_size=8, warmup_steps=3))
    env = envs.make_env("pendulum", config.env)
    pieces = update_pieces(config, env)
    assert set(pieces) == {"env", "act", "critic", "actor", "targets", "aux", "drop_grow"}
    changed = lambda a, b: any(not np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))
    for name in ("critic", "actor", "aux", "targets"):  # a piece that returned its carry unchanged would time nothing
        step, carry, _ = pieces[name]
        net = {"critic": "critic", "actor": "actor", "aux": "aux", "targets": "actor_target"}[name]
        before, after = (carry, jax.jit(step)(carry)) if name == "targets" else (carry[0], jax.jit(step)(carry)[0])
        assert changed(getattr(before, net), getattr(after, net)), name
    # the FLOP and byte model is test_flop_model_...'s; here each piece's counts are 1 FLOP and 1 byte
    cost = {"pieces": {name: {"flops": 1.0, "bytes": 1.0, "kernel_bytes": 1.0} for name in pieces}}
    prof = profile_pieces(config, env, clients=2, iters=2, repeats=1, cost=cost)
    rows = prof["pieces"]
    assert set(rows) == set(pieces) and all(r["s_per_call"] > 0 for r in rows.values())
    assert all(r["TFLOP_s"] == pytest.approx(2 / r["s_per_call"] / 1e12) for r in rows.values())  # 2 clients
    assert rows["actor"]["weighted_s"] == pytest.approx(0.5 * rows["actor"]["s_per_call"])
    assert prof["sum_s_per_step"] == pytest.approx(sum(r["weighted_s"] for r in rows.values()))
    assert profile_table(prof, 2 * prof["sum_s_per_step"]).row_count == len(rows) + 2


def test_traffic_counts_inputs_read_and_outputs_written_once():
    import jax.numpy as jnp
    from experiments.roofline import traffic

    x, y, unused = jnp.ones(100), jnp.ones(50), jnp.ones(1000)
    # x read once (used twice), y passed through (neither read nor written), unused never read;
    # two outputs written: 100 + 1 floats
    assert traffic(lambda x, y, u: (x * 2, y, jnp.sum(x)), x, y, unused) == (100 + 100 + 1) * 4
    assert traffic(lambda x, y, u: (x, y), x, y, unused) == 0


def test_trace_self_times_subtract_nested_events():
    from types import SimpleNamespace as Ev

    from experiments.bench_pieces import _self_times

    ev = lambda name, start, dur: Ev(name=name, start_ns=start, duration_ns=dur, end_ns=start + dur)
    # outer [0, 100) holds a [10, 40) (which holds b [15, 25)) and c [50, 60); d [100, 130) follows outer
    events = [ev("c", 50, 10), ev("outer", 0, 100), ev("b", 15, 10), ev("a", 10, 30), ev("d", 100, 30)]
    own = dict(_self_times(events))
    assert own == {"outer": 100 - 30 - 10, "a": 30 - 10, "b": 10, "c": 10, "d": 30}
    assert sum(own.values()) == 130  # the line's busy time, each ns counted once


def test_bench_peer_missing_is_a_clear_error(capsys, monkeypatch):
    import builtins

    real = builtins.__import__

    def no_sb3(name, *args, **kwargs):
        if name.startswith("stable_baselines3"):
            raise ImportError("No module named 'stable_baselines3'")
        return real(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_sb3)
    assert main(["bench", "--clients", "2", "--steps", "2", "--hidden", "8", "--batch-size", "4", "--peer", "1"]) == 2
    err = capsys.readouterr().err
    assert "fdrl bench: error:" in err and "bench extra" in err and "Traceback" not in err


def test_compile_only_compiles_each_group_once_and_writes_nothing(tmp_path, monkeypatch, capsys):
    from experiments.runner import compile_groups

    base = small_config(**TINY)  # a and b: the program of test_a_group_too_large_...'s first two cells
    cells = [Cell("a", base), Cell("b", base.replace(seed=7)), Cell("c", small_config(**{**TINY, "method": "FedKL"}))]
    rows, errors = compile_groups(cells)
    assert errors == []
    assert [r["cells"] for r in rows] == [["a", "b"], ["c"]]  # seeds share a program; another method is another
    assert [r["runs"] for r in rows] == [2 * base.seeds, base.seeds]
    assert all(r["compile_s"] > 0 and r["device_bytes"] > 0 for r in rows)
    monkeypatch.chdir(tmp_path)
    (tmp_path / "runs").write_text("not a folder")  # the default --out: no matter, as nothing is written
    # cell c's configuration: its program comes from the session's compilation cache
    assert main(["run", "--compile-only", *TINY_ARGV, "--method", "FedKL"]) == 0
    assert "compile" in capsys.readouterr().out
    assert [p.name for p in tmp_path.iterdir()] == ["runs"] and (tmp_path / "runs").read_text() == "not a folder"


def test_a_group_too_large_for_the_device_runs_as_programs_that_fit(tmp_path, monkeypatch, capsys):
    from fdrl_jax.communication import tree_bytes

    cells = [Cell(f"c{i}", small_config(**{**TINY, "seed": i})) for i in range(3)]
    plan = planning.plan_group(cells, tmp_path / "probe")
    assert plan.state_bytes == tree_bytes(plan.program.init(*plan.program.init_args))  # what init allocates, counted before
    per_cell = plan.state_bytes // 3
    monkeypatch.setattr(planning, "memory_budget", lambda devices: 2 * per_cell + per_cell // 2)
    out = tmp_path / "out"
    summaries, errors = run_cells(cells, out, progress=False)
    assert errors == [] and [s["batched_runs"] for s in summaries] == [4, 4, 2]
    batched = [json.loads((out / c.name / "config.json").read_text())["batched_with"] for c in cells]
    assert batched == [["c0", "c1"], ["c0", "c1"], ["c2"]]
    monkeypatch.setattr(planning, "memory_budget", lambda devices: None)
    for c in cells[:2]:  # split, the same numbers as alone (TINY's program; batched = alone: the grid test)
        run_group([c], tmp_path / "alone", progress=False)
        assert_same_rows(_rows(out / c.name), _rows(tmp_path / "alone" / c.name))

    # a cell that cannot fit alone: one line naming it and what to change, exit 2, nothing written
    monkeypatch.setattr(planning, "memory_budget", lambda devices: per_cell // 2)
    capsys.readouterr()
    big = tmp_path / "big"
    assert main(["run", "--method", "QAvg", "--rounds", "2", "--clients", "2", "--seeds", "2", "--td3.hidden", "8",
                 "--td3.batch-size", "4", "--td3.warmup-steps", "3", "--local-steps", "5", "--out", str(big),
                 "--name", "b", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("fdrl run: error: b: its 2 run(s) x 2 clients need ")
    assert "of it networks of width 8 and their optimizer states)" in err and "lower --td3.hidden" in err
    assert "--td3.buffer-size" not in err and "Traceback" not in err and not (big / "b").exists()
    # where the replay buffers take most of it, they are what the message blames
    assert main(["run", "--method", "QAvg", "--rounds", "2", "--clients", "2", "--seeds", "2", "--td3.hidden", "8",
                 "--td3.batch-size", "4", "--td3.warmup-steps", "3", "--local-steps", "500", "--out", str(big),
                 "--name", "b", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "of it replay buffers of 1,000 transitions in float32)" in err
    assert "--td3.buffer-size" in err and "--td3.hidden" not in err and not (big / "b").exists()


def _tree_bytes(folder):
    return {p.relative_to(folder): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_a_round_too_large_for_the_device_stops_before_anything_is_written(tmp_path, monkeypatch):
    """The state fits (plan_to_fit) but the compiled chunk, with its temporaries, does not: a clear error
    before any state is made or folder touched, here on resuming an interrupted run."""
    config = small_config(**TINY)
    cell = Cell("r", config)

    def interrupt(done):
        if done == 2:
            raise KeyboardInterrupt

    with pytest.raises(Interrupted):
        run_group([cell], tmp_path, progress=False, on_chunk=interrupt)
    before = _tree_bytes(tmp_path / "r")
    state_bytes = planning.plan_group([cell], tmp_path / "probe").state_bytes
    monkeypatch.setattr(planning, "memory_budget", lambda devices: None)
    monkeypatch.setattr(device_memory, "device_memory_limit", lambda: state_bytes + 1)  # the state alone would fit
    made = []
    planned = planning.plan_group
    monkeypatch.setattr(planning, "plan_group",
                        lambda *a, **kw: with_init(planned(*a, **kw), lambda *x: made.append(1)))
    with pytest.raises(RunError, match=r"^r: the compiled round needs .* GB of device memory \(.* GB of it round "
                                       r"state for 2 run\(s\) x 2 clients\), more than the .* a device allows; "
                                       r"run fewer seeds or clients at once \(--seeds, --clients\)") as err:
        run_group([cell], tmp_path, progress=False, resume=True)
    assert err.value.code == 2 and made == []
    assert _tree_bytes(tmp_path / "r") == before  # metrics and checkpoint untouched

    rows, errors = runner.compile_groups([cell])  # --compile-only reports it too
    assert rows[0]["device_bytes"] > state_bytes + 1 and len(errors) == 1 and "compiled round needs" in str(errors[0])


def test_running_out_of_device_memory_mid_run_is_a_clear_error_that_keeps_the_rounds_done(tmp_path, monkeypatch):
    import jax

    class FailsInRound3:  # the compiled chunk, failing as XLA does when an allocation fails
        def __init__(self, compiled):
            self.compiled, self.calls = compiled, 0

        def memory_analysis(self):
            return self.compiled.memory_analysis()

        def __call__(self, state, chunk_start):
            if chunk_start == 2:
                raise jax.errors.JaxRuntimeError("RESOURCE_EXHAUSTED: Out of memory while trying to allocate 1 bytes.")
            return self.compiled(state, chunk_start)

    timed = group_run.timed_compile
    monkeypatch.setattr(group_run, "timed_compile", lambda lowered: (FailsInRound3(timed(lowered)[0]), 0.0))
    config = small_config(**TINY)
    with pytest.raises(RunError, match=r"^m: the device ran out of memory in round 3 .* the rounds before it are in "
                                       r"metrics.jsonl \(last checkpoint: round 2\)") as err:
        run_group([Cell("m", config)], tmp_path, progress=False, checkpoint_every=1)
    assert err.value.code == 2
    assert len(_rows(tmp_path / "m")) == 2 * config.seeds and not (tmp_path / "m" / "summary.json").exists()


def test_only_running_out_of_device_memory_becomes_the_clear_error():
    import jax

    from experiments.device_memory import on_out_of_memory

    with pytest.raises(RunError, match="^too big$") as err:
        with on_out_of_memory(lambda: RunError("too big")):
            raise jax.errors.JaxRuntimeError("RESOURCE_EXHAUSTED: Out of memory while trying to allocate 8 bytes.")
    assert err.value.__cause__ is None and err.value.__suppress_context__  # no XLA traceback under it
    with pytest.raises(jax.errors.JaxRuntimeError, match="INTERNAL"):
        with on_out_of_memory(lambda: RunError("too big")):
            raise jax.errors.JaxRuntimeError("INTERNAL: something else")


def test_the_grids_that_results_md_runs_load_as_written():
    from pathlib import Path

    grids = Path(__file__).resolve().parents[1] / "experiments" / "grids"
    cells = {p.stem: load_grid(str(p)) for p in sorted(grids.glob("*.toml"))}
    assert {name: len(c) for name, c in cells.items()} == {"ablate": 4, "ablate_cartpole": 4, "alpha": 3, "long": 4,
                                                           "update_order": 2, "fedkl_std": 5, "fedkl_std_cartpole": 2}
    screens = ("fedkl_std", "fedkl_std_cartpole")  # 5 seeds, 64-wide
    assert all(c.config.seeds == (5 if name in screens else 10) for name, group in cells.items() for c in group)
    assert [c.config.fedkl.policy_std for c in cells["fedkl_std"]] == [0.1, 0.3, 1.0, 3.0, 10.0]
    assert [c.config.aux.step_size for c in cells["alpha"]] == [1e-5, 3e-4, 1e-3]
    assert {c.config.rounds for c in cells["long"]} == {200}
    assert [(c.config.td3.update_order, c.config.td3.hidden) for c in cells["update_order"]] == [
        ("insert-first", 64), ("sample-first", 64)]


def test_a_run_recorded_before_a_field_existed_resumes_where_that_field_holds_its_default(tmp_path):
    """config.json of a run made before `td3.update_order` existed lacks it: resumed as it was (insert-first,
    the default), exactly; asked for the other order, it is another configuration."""
    from experiments.run_folder import same_config
    from fdrl_jax.config import Config

    config = small_config(**TINY)
    full = _full_and_cut(config, tmp_path, 1)
    meta_path = tmp_path / "r" / "config.json"
    meta = json.loads(meta_path.read_text())
    del meta["config"]["td3"]["update_order"]
    meta_path.write_text(json.dumps(meta))
    other = config.replace(td3=dataclasses.replace(config.td3, update_order="sample-first"))
    with pytest.raises(RunError, match="holds a run of another configuration"):
        run_group([Cell("r", other)], tmp_path, progress=False, resume=True)
    resumed = run_group([Cell("r", config)], tmp_path, progress=False, resume=True)[0]
    assert resumed["final_return_seeds"] == full["final_return_seeds"]
    assert _rows(tmp_path / "r") == _rows(tmp_path / "full" / "r")
    defaults = Config().to_dict()
    assert not same_config({"rounds": 3}, {"rounds": 4}, defaults) and not same_config({}, {"gone": 1}, defaults)
    # `fdrl run --name r` of that configuration again: the finished run is skipped, not joined by r-1
    argv = ["run", *TINY_ARGV, "--out", str(tmp_path / "cli"), "--name", "r", "--no-progress"]
    assert main(argv) == 0
    meta_path = tmp_path / "cli" / "r" / "config.json"
    meta = json.loads(meta_path.read_text())
    del meta["config"]["td3"]["update_order"]
    meta_path.write_text(json.dumps(meta))
    assert main(argv) == 0 and sorted(p.name for p in (tmp_path / "cli").iterdir()) == ["r"]
