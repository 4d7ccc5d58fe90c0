"""Fuzzing the command line: every flag of every `fdrl` command given values of the wrong type and range,
unknown flags, conflicting pairs, odd paths, damaged run folders and grid files, bad environment variables
and resumes of runs that cannot be resumed. Each invocation must end in exit status 0 or 2, with at most
one line on stderr and no traceback, or reach the (stubbed) heavy work having passed every check; and no
file that existed before it may change. The commands run in-process with the compiling, training and
benchmarking stubbed out, so that the whole set takes seconds.
"""
from __future__ import annotations

import argparse
import json
from collections import Counter
from pathlib import Path

import pytest

from experiments import bench, bench_envs, cli, planning, rendezvous, runner

BAD = ["abc", "-1", "0", "1e3", "", "nan", "inf", "-inf", str(2**70), "none", "1,2", "0.5", "1"]
BASE = {"run": [], "table": ["2"], "grid": ["grid.toml"], "report": ["good", "--no-plots"], "bench": [], "bench-envs": []}
NAMES = ["", ".", "..", "../up", "a/b", "ä", "ö", "Run", "%2E", "x" * 300, "ä" * 130, "-", " ", "\t", "a\x00b"]
PATHS = ["", ".", "..", "/", "/dev/null", "no/such/folder", "file.txt", "file.txt/below", "runs/done", "mine",
         "ä", "x" * 300, "/proc/1/nope"]


class Accepted(BaseException):  # not an Exception: no handler of the command line may swallow it
    """The invocation passed every check and reached the (stubbed) heavy work."""


def _accept(*args, **kwargs):
    raise Accepted


def _finished_run(folder: Path, config: dict, name: str) -> None:
    folder.mkdir(parents=True)
    seeds = config["seeds"]
    (folder / "config.json").write_text(json.dumps({"name": name, "config": config, "label": "Ours+QAvg"}))
    rows = [{"round": r, "seed": s, "eval_return": -100.0 * (s + 1)} for r in range(3) for s in range(seeds)]
    (folder / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (folder / "summary.json").write_text(json.dumps({
        "final_return_seeds": [-100.0 * (s + 1) for s in range(seeds)], "final_return_mean": -100.0,
        "final_return_std": 0.0, "rounds": 3, "wall_seconds": 1.0, "final_window": 3}))


# (file, bytes) written over a copy of a good run, each damaging it as a hand edit or a crash could
DAMAGE = {
    "summary-list": ("summary.json", b"[]"), "summary-strings": ("summary.json", b'{"final_return_seeds": "x"}'),
    "summary-truncated": ("summary.json", b'{"final_re'), "summary-latin1": ("summary.json", b"\xe4\xff"),
    "config-null": ("config.json", b"null"), "config-no-config": ("config.json", b'{"label": "QAvg"}'),
    "config-seeds-text": ("config.json", b'{"config": {"task": "pendulum", "seeds": "2"}, "label": "QAvg"}'),
    "metrics-empty": ("metrics.jsonl", b""), "metrics-text-round": ("metrics.jsonl", b'{"round": "a"}\n'),
    "metrics-seed-99": ("metrics.jsonl", b'{"round": 0, "seed": 99, "eval_return": 1.0}\n'),
    "metrics-not-rows": ("metrics.jsonl", b"[1, 2]\n"), "metrics-nan-text": ("metrics.jsonl", b"NaN NaN\n"),
}

GRIDS = {
    "grid-base-list.toml": "name = 'g'\nbase = [1, 2]\n", "grid-grid-text.toml": "grid = 'method'\n",
    "grid-name-int.toml": "name = 3\n", "grid-not-toml.toml": "base = {\n", "grid-unknown.toml": "[base]\nnope = 1\n",
    "grid-bad-value.toml": "[base]\nrounds = -1\n", "grid-empty-axis.toml": "[grid]\nmethod = []\n",
    "grid-bad-method.toml": "[grid]\nmethod = ['NoSuch']\n", "grid-deep.toml": "[base.td3]\nhidden = 'wide'\n",
}


def _workspace(root: Path) -> Path:
    """Runs of every state that a mistaken command could harm, and the files that odd paths name."""
    config = cli.run_config([]).to_dict()
    _finished_run(root / "runs" / "done", config, "done")
    _finished_run(root / "good" / "done", config, "done")  # a folder that `fdrl report` takes as it is
    unfinished = root / "runs" / "half"  # rounds recorded, no checkpoint: --resume must refuse it
    _finished_run(unfinished, config, "half")
    (unfinished / "summary.json").unlink()
    _finished_run(root / "runs" / "other", {**config, "rounds": 7}, "other")  # another configuration
    _finished_run(root / "runs" / "run", config, "Run")  # `--name Run` on a disk that folds case
    for name, (file, data) in DAMAGE.items():
        _finished_run(root / "damaged" / name / "r", config, "r")
        (root / "damaged" / name / "r" / file).write_bytes(data)
    (root / "file.txt").write_text("a user's file that no command may replace\n")
    (root / "rows.json").write_text("[]\n")
    (root / "runs" / "notes" / "checkpoint").mkdir(parents=True)  # a user's folder among the runs
    (root / "runs" / "notes" / "metrics.jsonl").write_text("a user's file\n")
    (root / "mine").mkdir()
    (root / "mine" / "report.md").write_text("a user's notes, which no report may replace\n")
    (root / "grid.toml").write_text("name = 'g'\n[base]\nrounds = 2\nclients = 2\n[grid]\nmethod = ['QAvg']\n")
    (root / "latin1.toml").write_bytes(b"name = '\xe4'\n")
    for name, text in GRIDS.items():
        (root / name).write_text(text)
    return root


def _value_flags() -> list[tuple[str, str, bool]]:
    """(command, flag, takes a value) for every option of every command."""
    flags = []
    for command, parser in cli._parser().commands.items():
        for action in parser._actions:
            if isinstance(action, argparse._HelpAction) or not action.option_strings:
                continue
            flags.append((command, action.option_strings[-1], action.nargs != 0))
    return flags


def invocations() -> list[tuple[str, list[str], dict[str, str]]]:
    """(category, argv, environment) of every invocation the fuzz test makes."""
    cases = []
    for command, flag, takes_value in _value_flags():
        if takes_value:
            cases += [("flag values", [command, *BASE[command], f"{flag}={v}"], {}) for v in BAD]
            cases.append(("flag without its value", [command, *BASE[command], flag], {}))
        else:
            cases.append(("switch given a value", [command, *BASE[command], f"{flag}=1"], {}))
    cases += [("positional values", ["table", v], {}) for v in BAD]
    cases += [("positional values", [command], {}) for command in ("grid", "report")]  # missing
    cases += [("unknown names", argv, {}) for argv in (
        ["nope"], ["--nope"], ["run", "--nope", "1"], ["run", "--td3.nope=1"], ["run", "-x"], ["run", "extra"],
        ["bench", "--task", "nope"], ["bench", "--method", "nope"], ["bench-envs", "--tasks", "nope,pendulum"],
        ["run", "--task", "gym:NoSuch-v0"], ["run", "--method", "Ours+Nope"], ["table", "9"])]
    cases += [("unknown names", [command, *BASE[command], "--nope"], {}) for command in BASE]
    cases += [("conflicting pairs", argv, {}) for argv in (
        ["run", "--force", "--resume"], ["table", "2", "--force", "--resume"], ["grid", "grid.toml", "--force", "--resume"],
        ["run", "--num-processes", "2"], ["run", "--process-id", "1"], ["run", "--coordinator", "h:1", "--num-processes",
        "2", "--process-id", "2"], ["run", "--coordinator", "h:1"], ["run", "--st", "--no-st"],
        ["run", "--method", "QAvg", "--st", "--aux.lr", "0"], ["report", "runs", "damaged"],
        ["run", "--rounds", "70000", "--local-steps", "70000"], ["run", "--td3.hidden", "100000000"],
        ["run", "--seed", str(2**32)], ["run", "--seed", str(2**63)])]
    cases += [("odd paths", [command, *BASE[command], "--out", p], {}) for command in BASE for p in PATHS]
    cases += [("odd paths", ["grid", p], {}) for p in [*PATHS, "latin1.toml", "file.txt"]]
    cases += [("odd paths", ["report", p], {}) for p in PATHS]
    cases += [("odd paths", ["run", "--name", n], {}) for n in NAMES]
    cases += [("damaged run folders", ["report", f"damaged/{name}", "--no-plots"], {}) for name in DAMAGE]
    cases += [("damaged run folders", ["report", f"damaged/{name}/r"], {}) for name in DAMAGE]
    cases += [("grid files", ["grid", name], {}) for name in GRIDS]
    cases += [("environment", ["run"], {var: v}) for var, values in (
        ("JAX_COORDINATOR_ADDRESS", ["abc", "host:", ":1", "h:99999", "h:x", ""]),
        ("JAX_NUM_PROCESSES", ["abc", "0", "-1"]), ("JAX_PROCESS_ID", ["abc", "-1"])) for v in values]
    cases += [("environment", ["run"], {"JAX_COORDINATOR_ADDRESS": "h:1", var: v})
              for var, v in (("JAX_NUM_PROCESSES", "abc"), ("JAX_PROCESS_ID", "x"), ("JAX_NUM_PROCESSES", "2"))]
    cases += [("resume", ["run", *argv, "--out", "runs"], {}) for argv in (
        ["--resume"], ["--resume", "--name", "hlaf"], ["--resume", "--name", "half"], ["--resume", "--name", "other"],
        ["--resume", "--name", "done"], ["--name", "half"], ["--name", "other"], ["--name", "run"],
        ["--resume", "--name", "run"], ["--resume", "--name", ""], ["--resume", "--name", "notes"],
        ["--force", "--name", "notes"], ["--name", "notes"])]
    return cases


def _hashes(root: Path) -> dict[str, tuple | str]:
    """Every file's size, modification time and inode: a write, even of the same bytes, or a replacement
    changes them (and reading every file's bytes after each of the ~2,000 invocations took seconds)."""
    return {str(p.relative_to(root)): (s.st_size, s.st_mtime_ns, s.st_ino) if p.is_file() else "dir"
            for p in sorted(root.rglob("*")) for s in [p.stat()]}


def _invoke(argv: list[str]) -> int | str:
    try:
        return cli.main(argv)
    except SystemExit as exit_:  # argparse's refusals (2), --version (0)
        return exit_.code
    except Accepted:
        return "accepted"
    except Exception as err:  # the defect this test looks for, named in its failure list
        return f"traceback: {type(err).__name__}: {str(err)[:200]}"


def test_no_invocation_ends_in_a_traceback_or_changes_a_file(tmp_path, monkeypatch, capsys):
    ws = _workspace(tmp_path)
    monkeypatch.chdir(ws)
    for target, name in ((planning, "make_env"), (runner, "run_cells"), (runner, "compile_groups"),
                         (bench, "main_bench"), (bench_envs, "main_bench"), (rendezvous, "meet")):
        monkeypatch.setattr(target, name, _accept)
    for var in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"):
        monkeypatch.delenv(var, raising=False)
    cases, outcomes, failures = invocations(), Counter(), []
    before = _hashes(ws)
    for category, argv, environ in cases:
        with monkeypatch.context() as m:
            for var, value in environ.items():
                m.setenv(var, value)
            status = _invoke(argv)
        err = capsys.readouterr().err
        now = _hashes(ws)
        changed = sorted(p for p in before if now.get(p) != before[p])
        added = sorted(set(now) - set(before))
        outcomes[category, status] += 1
        if status not in (0, 2, "accepted") or "Traceback" in err or err.count("\n") > 1 or changed \
                or (status == 2 and added) or (status == 2 and not err.startswith("fdrl")):
            failures.append((category, argv, environ, status, err[:300], changed, added))
        before = now  # what an accepted command (a report) wrote is the next one's "existing" file
    assert not failures, "\n".join(map(repr, failures))
    assert len(cases) >= 900 and {c for c, _ in outcomes} >= {
        "flag values", "switch given a value", "unknown names", "conflicting pairs", "odd paths",
        "damaged run folders", "grid files", "environment", "resume", "positional values"}
    refused = sum(n for (c, s), n in outcomes.items() if s == 2)
    assert refused > len(cases) // 2 and outcomes["damaged run folders", 2] == 2 * len(DAMAGE)
    assert outcomes["grid files", 2] == len(GRIDS) and outcomes["environment", 2] == 14


def test_the_fuzzed_resumes_each_refuse_with_their_own_reason(tmp_path, monkeypatch, capsys):
    ws = _workspace(tmp_path)
    monkeypatch.chdir(ws)
    monkeypatch.setattr(planning, "make_env", _accept)
    before = _hashes(ws)
    reasons = {
        ("--resume",): "--resume needs --name",
        ("--resume", "--name", "hlaf"): "--resume: no run named 'hlaf' in runs; the runs there: done, half, notes, other, run",
        ("--resume", "--name", "other"): "holds a run of another configuration",
        ("--name", "half"): "holds an unfinished run; pass --resume",
        ("--resume", "--name", "run"): "runs/run holds the run 'Run', not 'run' (this disk folds their names",
        ("--resume", "--name", ""): "name: expected a non-empty run name",
        ("--resume", "--name", "notes"): "runs/notes holds files that no fdrl run wrote",
        ("--force", "--name", "notes"): "runs/notes holds files that no fdrl run wrote",
    }
    for argv, reason in reasons.items():
        assert _invoke(["run", *argv, "--out", "runs"]) == 2, argv
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and reason in err, (argv, err)
    # rounds recorded and no checkpoint (a run killed before its first): --resume runs it again from round 1
    assert _invoke(["run", "--resume", "--name", "half", "--out", "runs"]) == "accepted"
    assert "has rounds recorded but no checkpoint to continue from" in capsys.readouterr().out
    assert _hashes(ws) == before


ISSUE_CASES = {  # the cases that the hardening was asked for, each refused in its own words
    ("bench", "--out", "file.txt"): "argument --out: 'file.txt' exists; name a new file (nothing is replaced)",
    ("run", "--seed", str(2**63)): "seed: got 9223372036854775808; must be an integer in [0, 2**32)",
    ("run", "--coordinator", "host"): "argument --coordinator: got 'host'; expected HOST:PORT with a port in 1..65535",
    ("run", "--coordinator", "host:x"): "got 'host:x'; expected HOST:PORT",
    ("grid", "grid-base-list.toml"): "fdrl grid: error: base: got [1, 2]; expected a table ([base])",
    ("grid", "grid-grid-text.toml"): "fdrl grid: error: grid: got 'method'; expected a table ([grid])",
    ("grid", "latin1.toml"): "grid: latin1.toml is not UTF-8 text",
    ("report", "damaged/summary-list"): "(summary.json: expected numbers final_return_mean, final_return_std",
    ("report", "damaged/metrics-text-round"): "(metrics.jsonl line 1: expected an object with round (integer >= 0)",
    ("report", "damaged/metrics-empty"): "(metrics.jsonl: expected one row per round and seed",
    ("run", "--td3.hidden", "100000000"): "td3.hidden: got 100000000; must be an integer in [1, 46340]",
    ("run", "--checkpoint-every", "-1"): "argument --checkpoint-every: expected an integer in [0, 2**31), got '-1'",
    ("run", "--devices", "0"): "argument --devices: expected an integer in [1, 2**31), got '0'",
    ("run", "--out", "runs/done"): "'runs/done' is one run's folder; name the folder that holds the runs (runs)",
    ("run", "--name", ""): "name: expected a non-empty run name",
    ("report", "good", "--out", "mine"): "out: mine/report.md exists and no fdrl report wrote it",
}


def test_each_case_of_the_hardening_is_refused_in_its_own_line(tmp_path, monkeypatch, capsys):
    ws = _workspace(tmp_path)
    monkeypatch.chdir(ws)
    monkeypatch.setattr(planning, "make_env", _accept)
    before = _hashes(ws)
    for argv, reason in ISSUE_CASES.items():
        assert _invoke(list(argv)) == 2, argv
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and reason in err, (argv, err)
    monkeypatch.setenv("JAX_NUM_PROCESSES", "abc")
    assert _invoke(["run", "--coordinator", "h:1"]) == 2
    assert capsys.readouterr().err == "fdrl run: error: JAX_NUM_PROCESSES: expected an integer in [1, 2**31), got 'abc'\n"
    assert _hashes(ws) == before


def test_out_of_memory_anywhere_is_one_line_and_other_errors_are_not_hidden(monkeypatch, capsys):
    class XlaRuntimeError(RuntimeError):  # as jaxlib raises it, from any stage of a command
        pass

    def out_of_memory(argv):
        raise XlaRuntimeError("RESOURCE_EXHAUSTED: Out of memory while trying to allocate 8.00GiB.\nBuffer 1: ...")

    monkeypatch.setattr(cli, "_main", out_of_memory)
    assert cli.main(["table", "2"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("fdrl table: error: the device ran out of memory (RESOURCE_EXHAUSTED: Out of memory while "
                          "trying to allocate 8.00GiB.); with several processes on one GPU, set "
                          "XLA_PYTHON_CLIENT_MEM_FRACTION") and err.count("\n") == 1
    monkeypatch.setattr(cli, "_main", lambda argv: 1 / 0)
    with pytest.raises(ZeroDivisionError):  # a defect is not disguised as a machine's failure
        cli.main(["run"])
