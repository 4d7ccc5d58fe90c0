import json
import os
import signal
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from experiments.cli import main
from fdrl_jax import compile_cache
from fdrl_jax.config import AuxConfig, Config, ConfigError, parse_method, validate
from tests.helpers import TINY_ARGV


@pytest.mark.parametrize(
    "argv,needle",
    [
        (["--task", "nope"], "task: unknown task 'nope'; allowed: ant, bipedalwalkerhardcore, cartpole, halfcheetah"),
        (["--env.obs-noise", "-1"], "env.obs_noise: got -1.0; must be >= 0"),
        (["--env.obs-noise", "inf"], "env.obs_noise: got inf; must be a finite number"),
        (["--td3.actor-lr", "nan"], "td3.actor_lr: got nan; must be a finite number"),
        (["--env.noise-mode", "multiplicative"], "env.noise_mode: got 'multiplicative'; allowed: additive, append"),
        (["--env.noise-features", "4"], "env.noise_features: got 4; only used with env.noise_mode append"),
        (["--env.physics", "mass"], "env.physics: got 'mass' for pendulum; allowed: auto, none, or a comma list of"),
        (["--env.backend", "physx"], "env.backend: got 'physx'; allowed: auto, mjx, mujoco, generalized, positional, spring"),
        (["--method", "fedprox"], "method: unknown method 'fedprox'"),
        (["--sparse.sparsity", "1.0"], "sparse.sparsity: got 1.0; must be in [0, 1)"),
        (["--sparse.sparsity", "-0.1"], "sparse.sparsity: got -0.1; must be in [0, 1)"),
        (["--clients", "0"], "clients: got 0; must be an integer >= 1"),
        (["--clients", "abc"], "argument --clients: expected an integer, got 'abc'"),
        (["--aux.l1", "both"], "aux.l1: got 'both'; allowed: td, literal"),
        (["--bogus"], "fdrl run: error: unrecognized arguments: --bogus"),  # said by the command, as the others
        (["--force", "--resume"], "argument --resume: not allowed with argument --force"),
        (["--client", "5"], "fdrl run: error: unrecognized arguments: --client 5"),  # a prefix is not the flag it begins
    ],
)
def test_bad_arguments_exit_2_with_one_line(tmp_path, capsys, argv, needle):
    with pytest.raises(SystemExit) as exc:
        code = main(["run", "--out", str(tmp_path), *argv])
        raise SystemExit(code)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and needle in err, err
    assert not any(tmp_path.iterdir())  # nothing written


@pytest.mark.parametrize(
    "argv,needle",
    [
        (["--peer", "-1"], "argument --peer: expected an integer in [0, 2**31), got '-1'"),
        (["--repeats", "3,5"], "argument --repeats: expected an integer in [1, 2**31), got '3,5'"),  # one value, not a list
        (["--steps", "0"], "argument --steps: expected an integer in [1, 2**31), got '0'"),
        (["--clients", "5,0"], "argument --clients: expected integers in [1, 2**31) separated by commas, got '5,0'"),
        (["--out", "."], "argument --out: '.' is a folder; expected a file name such as rows.json"),
        (["--clients", "5", "--pieces", "7"], "fdrl bench: error: pieces: got 7; each must be one of the client counts "
         "timed (5)"),
        (["--clients", "5,6", "--devices", "99"], "fdrl bench: error: devices: got 99; this job sees"),
        (["--out", "missing/rows.json"], "argument --out: 'missing/rows.json': folder missing does not exist"),
    ],
)
def test_bench_bad_arguments_exit_2_with_one_line(tmp_path, monkeypatch, capsys, argv, needle):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exc:
        raise SystemExit(main(["bench", *argv]))  # argparse's errors exit; the rest return 2
    assert exc.value.code == 2
    out, err = capsys.readouterr()
    assert needle in err and "Traceback" not in err, err
    assert out == "" and not any(tmp_path.iterdir())  # before anything is timed or written


def test_out_that_is_a_file_exits_2_and_leaves_it_alone(tmp_path, capsys):
    taken = tmp_path / "results.txt"
    taken.write_text("kept")
    for argv in (["run", "--out", str(taken)], ["table", "2", "--out", str(taken / "t2")]):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2
        assert f"argument --out: '{argv[-1]}': {taken} is a file, not a folder" in capsys.readouterr().err
    assert taken.read_text() == "kept" and [p.name for p in tmp_path.iterdir()] == ["results.txt"]


def test_default_out_is_checked_before_anything_runs(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "runs").write_text("kept")
    for argv, shown in ((["run"], "runs"), (["table", "2"], "runs/table2")):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err == f"fdrl {argv[0]}: error: out: {shown!r}: runs is a file, not a folder\n", err
    assert (tmp_path / "runs").read_text() == "kept"


@pytest.mark.skipif(not Path("/proc/self").is_dir(), reason="needs Linux's /proc")
def test_out_on_a_file_system_that_refuses_writes_exits_2(capsys):
    # os.access says /proc is writable to root; only making something there tells
    for argv, needle in ((["run", "--out", "/proc/fdrl-runs"], "'/proc/fdrl-runs': cannot write in /proc"),
                         (["bench", "--out", "/proc/rows.json"], "'/proc/rows.json': cannot write in /proc")):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2
        assert f"fdrl {argv[0]}: error: argument --out: {needle}" in capsys.readouterr().err


def test_a_write_that_fails_mid_run_ends_in_one_line(tmp_path, monkeypatch, capsys):
    from experiments import run_folder

    def full(self, name, data):
        raise OSError(28, "No space left on device", str(self.path / name))

    monkeypatch.setattr(run_folder.RunFolder, "write_json", full)
    argv = ["run", "--out", str(tmp_path), "--name", "r", *TINY_ARGV, "--no-progress"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err == f"fdrl run: error: {tmp_path / 'r' / 'config.json'}: No space left on device\n", err


def test_tensorboard_without_tensorboardx_exits_2_before_anything_runs(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "tensorboardX", None)  # import fails as when it is not installed
    assert main(["run", "--out", str(tmp_path), "--tensorboard"]) == 2
    err = capsys.readouterr().err
    assert "fdrl run: error: tensorboard: needs tensorboardX: pip install -e '.[tensorboard]' in the fdrl_jax checkout" in err
    assert not any(tmp_path.iterdir())
    # the library's callers too: before anything is compiled or written
    from experiments.cells import Cell, RunError
    from experiments.runner import run_cells, run_group
    from tests.helpers import small_config

    cell = Cell("r", small_config(rounds=1, local_steps=2, clients=2))
    for run in (run_group, run_cells):
        with pytest.raises(RunError, match=r"^tensorboard: needs tensorboardX: pip install"):
            run([cell], tmp_path / "out", progress=False, tensorboard=True)
    assert not (tmp_path / "out").exists()


def test_version_names_the_library_and_jax(capsys):
    import jax

    import fdrl_jax

    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.startswith(f"fdrl_jax {fdrl_jax.__version__} (jax {jax.__version__}, flax ")
    with open(Path(__file__).resolve().parent.parent / "pyproject.toml", "rb") as f:
        assert tomllib.load(f)["project"]["version"] == fdrl_jax.__version__  # one version, two places


def test_paper_labels_parse():
    assert parse_method("Ours+QAvg") == ("qavg", True, True)
    assert parse_method("ST+FedAvg") == ("qavg", True, False)
    assert parse_method("am+qavg") == ("qavg", False, True)
    assert parse_method("QAvg") == ("qavg", None, None)
    c = validate(Config(method="AM+QAvg"))
    assert (c.method, c.st, c.am, c.label) == ("qavg", False, True, "AM+QAvg")
    with pytest.raises(ConfigError, match="prefix"):
        parse_method("Mine+QAvg")


def test_bare_method_is_the_plain_baseline_and_switches_compose():
    c = validate(Config())
    assert c.label == "Ours+QAvg" and (c.st, c.am) == (True, True)
    c = validate(Config(method="QAvg"))
    assert (c.st, c.am, c.label) == (False, False, "QAvg")
    c = validate(Config(method="FedAvg", st=True))
    assert (c.st, c.am, c.label) == (True, False, "ST+QAvg")
    assert validate(c) == c  # a resolved config validates to itself
    with pytest.raises(ConfigError, match="^st: set off, which conflicts with method 'Ours\\+QAvg'"):
        validate(Config(method="Ours+QAvg", st=False))


def test_task_defaults_resolved():
    c = validate(Config())
    assert c.rounds == 60 and c.td3.gamma == 0.98 and c.td3.actor_lr == 1e-3 and c.td3.warmup_steps == 1000
    assert c.aux.step == "normalized" and c.aux.step_size == 1e-3  # the actor's lr unless set
    assert validate(Config(aux=AuxConfig(step="raw"))).aux.step_size == pytest.approx(1e-4)  # a tenth of it
    c = validate(Config(task="cartpole", rounds=7))
    assert c.rounds == 7


def test_small_run_writes_config_metrics_and_summary(tmp_path):
    argv = ["run", "--out", str(tmp_path), "--name", "r", "--rounds", "3", "--local-steps", "20", "--clients", "2",
            "--seeds", "2", "--chunk-rounds", "2", "--td3.hidden", "16", "--td3.batch-size", "8",
            "--td3.warmup-steps", "10", "--sparse.topology-interval", "7", "--no-progress"]
    assert main(argv) == 0
    run = tmp_path / "r"
    meta = json.loads((run / "config.json").read_text())
    assert meta["label"] == "Ours+QAvg" and meta["config"]["clients"] == 2 and meta["aux_l1_reading"] == "td"
    assert meta["sparsity"]["actor"]["SparseMLP_0/SparseDense_1/kernel"] == pytest.approx(1 - 128 / 256)
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [(r["round"], r["seed"]) for r in rows] == [(0, 0), (0, 1), (1, 0), (1, 1), (2, 0), (2, 1)]
    for key in ("eval_return", "upload_bytes_dense", "upload_bytes_sparse", "download_bytes_dense",
                "download_bytes_sparse", "critic_loss"):
        assert key in rows[-1]
    assert len(rows[0]["eval_return_clients"]) == 2
    summary = json.loads((run / "summary.json").read_text())
    finals = [sum(r["eval_return"] for r in rows if r["seed"] == s) / 3 for s in (0, 1)]
    assert summary["final_return_seeds"] == pytest.approx(finals)
    # a second run with the same name never overwrites the first (a cheaper one: only the folder matters)
    assert main(argv[:5] + TINY_ARGV + ["--no-progress"]) == 0
    assert (tmp_path / "r-1" / "summary.json").exists()
    assert json.loads((run / "summary.json").read_text()) == summary
    # what a run killed before its config.json leaves (an empty checkpoint folder) is the rerun's own folder
    (tmp_path / "k" / "checkpoint").mkdir(parents=True)
    assert main(argv[:3] + ["--name", "k"] + TINY_ARGV + ["--no-progress"]) == 0
    assert (tmp_path / "k" / "summary.json").exists() and not (tmp_path / "k-1").exists()


@pytest.mark.parametrize("sig,status", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_sigterm_and_ctrl_c_finish_the_chunk_checkpoint_and_exit(tmp_path, sig, status):
    """A scheduler's SIGTERM (preemption) is Ctrl-C: the chunk in flight is written and checkpointed,
    wherever the signal lands (here mostly between chunks, while rows are written)."""
    tiny = ["--method", "QAvg", "--clients", "2", "--rounds", "200", "--chunk-rounds", "1", "--local-steps", "5",
            "--td3.hidden", "8", "--td3.batch-size", "4", "--td3.warmup-steps", "3"]
    root = Path(__file__).resolve().parent.parent
    argv = [sys.executable, "-m", "experiments.cli", "run", "--out", str(tmp_path), "--name", "t", "--no-progress", *tiny]
    proc = subprocess.Popen(argv, cwd=root, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    for line in proc.stdout:
        if line.startswith("round"):  # the first chunk is done: the rounds run
            proc.send_signal(sig)
            break
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == status, err
    prefix = "SIGTERM: " if sig == signal.SIGTERM else ""
    assert f"fdrl run: {prefix}interrupted after round " in err and "checkpoint saved, continue with --resume" in err
    stopped = int(err.split("interrupted after round ")[1].split(";")[0])
    assert 1 <= stopped < 200 and (tmp_path / "t" / "checkpoint" / str(stopped)).is_dir()
    assert len((tmp_path / "t" / "metrics.jsonl").read_text().splitlines()) == stopped


def test_runs_compile_through_one_persistent_cache_that_the_environment_places_or_turns_off(tmp_path, monkeypatch):
    for name in ("FDRL_COMPILE_CACHE", "JAX_COMPILATION_CACHE_DIR", "XDG_CACHE_HOME"):
        monkeypatch.delenv(name, raising=False)
    assert compile_cache.folder() == Path.home() / ".cache" / "fdrl_jax" / "xla"
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert compile_cache.folder() == tmp_path / "xdg" / "fdrl_jax" / "xla"
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "jax"))  # JAX's own setting comes next
    assert compile_cache.folder() == tmp_path / "jax"
    monkeypatch.setenv("FDRL_COMPILE_CACHE", str(tmp_path / "ours"))  # and ours first
    assert compile_cache.folder() == tmp_path / "ours"
    monkeypatch.setenv("FDRL_COMPILE_CACHE", "off")
    assert compile_cache.folder() is None and compile_cache.use() is None
    (tmp_path / "file").write_text("")
    monkeypatch.setenv("FDRL_COMPILE_CACHE", str(tmp_path / "file" / "xla"))  # cannot be made: no cache
    assert compile_cache.use() is None
    # a program that a process without eviction wrote has no access time, without which JAX's eviction
    # fails every later write: it gets one, its modification time
    cache = tmp_path / "xdg" / "fdrl_jax" / "xla"
    cache.mkdir(parents=True)
    (cache / "jit_other-0123-cache").write_bytes(b"x")
    env = {k: v for k, v in os.environ.items() if k not in ("JAX_COMPILATION_CACHE_DIR", "FDRL_COMPILE_CACHE")}
    env["XDG_CACHE_HOME"] = str(tmp_path / "xdg")
    root = Path(__file__).resolve().parent.parent
    done = subprocess.run([sys.executable, "-m", "experiments.cli", "run", "--out", str(tmp_path / "runs"),
                           "--no-progress", *TINY_ARGV], cwd=root, env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "compilation cache" not in done.stderr  # JAX's warning of a write that failed
    written = [p for p in cache.iterdir() if p.name.endswith("-cache") and p.name != "jit_other-0123-cache"]
    assert written and all(p.with_name(p.name[:-len("cache")] + "atime").exists() for p in written)
    stamp = (cache / "jit_other-0123-atime").read_bytes()
    assert int.from_bytes(stamp, "little") == (cache / "jit_other-0123-cache").stat().st_mtime_ns


def test_console_script_entry_point_help():
    out = subprocess.run([sys.executable, "-m", "experiments.cli", "run", "--help"], capture_output=True, text=True)
    assert out.returncode == 0 and "--sparse.sparsity" in out.stdout


def test_a_flower_runs_flags_parse_as_fdrl_runs_without_the_command_line(capsys):
    from types import SimpleNamespace

    from experiments.cli import run_config
    from fdrl_jax.flags import parse_config
    from fdrl_jax.flower.apps import FlowerRunError, config_of

    flags = ["--task", "cartpole", "--method", "ST+FedKL", "--clients", "3", "--aux.step", "normalized"]
    assert parse_config(flags) == run_config(flags)
    assert config_of(SimpleNamespace(run_config={"flags": " ".join(flags)})) == run_config(flags)
    with pytest.raises(FlowerRunError, match=r"^run config 'flags' \('--clients 0'\): clients: got 0"):
        config_of(SimpleNamespace(run_config={"flags": "--clients 0"}))
    with pytest.raises(FlowerRunError, match=r"flags: error: unrecognized arguments: --resume$"):
        config_of(SimpleNamespace(run_config={"flags": "--resume"}))  # how to run is not a Flower run's flag
    with pytest.raises(SystemExit) as exit_:
        parse_config(["--td3.hidden", "wide"])
    assert exit_.value.code == 2 and capsys.readouterr().err.count("\n") == 1


@pytest.mark.parametrize("platforms", ["tpu", "no-such-platform"])
def test_a_platform_jax_cannot_start_is_one_line(platforms, tmp_path):
    env = {**os.environ, "JAX_PLATFORMS": platforms}
    done = subprocess.run([sys.executable, "-m", "experiments.cli", "run", "--rounds", "1", "--out", str(tmp_path)],
                          env=env, capture_output=True, text=True, timeout=300, cwd=Path(__file__).resolve().parents[1])
    assert done.returncode == 2 and done.stderr.count("\n") == 1, done.stderr
    assert done.stderr.startswith(f"fdrl run: error: JAX_PLATFORMS: {platforms!r} names a platform JAX cannot "
                                  "start here (")
    assert list(tmp_path.iterdir()) == []
