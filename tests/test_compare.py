"""Paired comparisons in reports: rliable's probability of improvement, bootstrap intervals, verdicts, and
the merging of several run folders into one report."""
import csv
import json

import numpy as np
import pytest

from experiments.cli import main
from experiments.compare import compare, probability_of_improvement, schedule_difference, verdict


def test_probability_of_improvement_counts_pairs_and_ties_by_hand():
    # pairs (x, y): (1, 2) win, (1, 3) win, (2, 2) tie, (2, 3) win -> 3.5 / 4
    assert probability_of_improvement([1, 2], [2, 3]) == 0.875
    assert probability_of_improvement([2, 3], [1, 2]) == 0.125  # P(Y > X) + P(X > Y) = 1
    assert probability_of_improvement([5, 5], [5, 5]) == 0.5


def test_bootstrap_interval_holds_the_difference_and_separates_clear_cases():
    x = np.arange(10.0)
    d, lo, hi, p, p_lo, p_hi = compare(x, x + 100)
    assert d == 100 and 90 < lo < 100 < hi < 110 and p == p_lo == p_hi == 1.0
    assert verdict(lo, hi) == "better"
    d, lo, hi, p, *_ = compare(x + 100, x)
    assert d == -100 and verdict(lo, hi) == "worse" and p == 0.0
    d, lo, hi, p, p_lo, p_hi = compare(x, x[::-1].copy())
    assert d == 0 and lo < 0 < hi and p == 0.5 and p_lo < 0.5 < p_hi and verdict(lo, hi) == "no difference at 95%"
    # the bootstrap's interval of a mean difference: about 1.96 standard errors of it each side
    rng = np.random.default_rng(1)
    a, b = rng.normal(0, 1, 40), rng.normal(0.3, 1, 40)
    d, lo, hi, *_ = compare(a, b)
    se = np.sqrt(a.var() / 40 + b.var() / 40)
    assert (hi - lo) / 2 == pytest.approx(1.96 * se, rel=0.1)
    with pytest.raises(ValueError, match="at least 2 seeds"):
        compare([1.0], [1.0, 2.0])


def test_schedule_difference_ignores_the_method_and_names_dotted_fields():
    a = {"method": "qavg", "st": False, "rounds": 10, "td3": {"hidden": 8, "lr": 1}, "sparse": {"sparsity": 0.5}}
    b = {"method": "qavg", "st": True, "rounds": 20, "td3": {"hidden": 16, "lr": 1}, "sparse": {"sparsity": 0.9}}
    assert schedule_difference(a, b) == ["rounds", "td3.hidden"]
    assert schedule_difference(a, a) == []


def _run(folder, label, seeds, task="pendulum", rounds=3, **config):
    folder.mkdir(parents=True)
    method = label.split("+")[-1].lower()
    cfg = {"task": task, "method": method, "seeds": len(seeds), "rounds": rounds, "clients": 2, **config}
    (folder / "config.json").write_text(json.dumps({"config": cfg, "label": label}))
    rows = [{"round": r, "seed": s, "eval_return": v} for r in range(rounds) for s, v in enumerate(seeds)]
    (folder / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (folder / "summary.json").write_text(json.dumps({
        "final_return_seeds": list(seeds), "final_return_mean": float(np.mean(seeds)),
        "final_return_std": float(np.std(seeds)), "rounds": rounds, "wall_seconds": 1.0, "final_window": rounds}))


def test_report_merges_folders_and_compares_each_variant_with_its_baseline(tmp_path, capsys):
    base = [-300.0 + i for i in range(10)]
    _run(tmp_path / "a" / "qavg", "QAvg", base)
    _run(tmp_path / "b" / "ours", "Ours+QAvg", [v + 50 for v in base])
    _run(tmp_path / "b" / "st", "ST+QAvg", base[::-1])
    _run(tmp_path / "b" / "am", "AM+QAvg", base, rounds=5)  # another schedule: named, not compared
    _run(tmp_path / "b" / "fedkl", "Ours+FedKL", base)  # no FedKL run
    before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    assert main(["report", str(tmp_path / "a"), str(tmp_path / "b")]) == 2  # several folders need --out
    assert "out: several folders are merged" in capsys.readouterr().err
    out = tmp_path / "report"
    assert main(["report", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(out), "--no-plots"]) == 0
    assert {p: p.read_bytes() for p in before} == before  # the runs are read, never written
    md = (out / "report.md").read_text()
    assert "| pendulum | Ours+QAvg | QAvg | +50.00 [" in md and "| 1.00 [1.00, 1.00] | 10 / 10 | better |" in md
    assert "| pendulum | ST+QAvg | QAvg | +0.00 [" in md and "| no difference at 95% |" in md
    assert "AM+QAvg on pendulum: not compared with QAvg, their settings differ in rounds" in md
    assert "Ours+FedKL on pendulum: no FedKL run to compare with" in md
    rows = list(csv.DictReader((out / "comparisons.csv").open()))
    assert [(r["variant"], r["verdict"]) for r in rows] == [("Ours+QAvg", "better"), ("ST+QAvg", "no difference at 95%")]
    assert len((out / "report.csv").read_text().splitlines()) == 6


def test_a_sweep_reports_each_run_named_by_what_differs_and_pairs_within_its_settings(tmp_path, capsys):
    """Two `--name keep` runs of QAvg that differ in --td3.hidden (the CLI names the second keep-1), each with
    its Ours+QAvg: one row per run, named by its run name and the flags where it differs from the others;
    each Ours+QAvg compared with the QAvg of its own width, and each width with the first of its method
    (the same configuration twice is no sweep). A run's own folder makes a report of it."""
    base = [float(v) for v in range(10)]
    for name, hidden, gain in (("keep", 16, 50), ("keep-1", 32, -50)):
        _run(tmp_path / "a" / name, "QAvg", base, td3={"hidden": hidden})
        _run(tmp_path / "a" / f"ours-{name}", "Ours+QAvg", [v + gain for v in base], td3={"hidden": hidden})
    assert main(["report", str(tmp_path / "a"), "--no-plots"]) == 0
    md = (tmp_path / "a" / "report.md").read_text()
    for row in ("QAvg (keep: td3.hidden=16)", "QAvg (keep-1: td3.hidden=32)", "Ours+QAvg (ours-keep: td3.hidden=16)",
                "Ours+QAvg (ours-keep-1: td3.hidden=32)"):
        assert f"| {row} |" in md, row
    verdicts = {(r["variant"], r["baseline"]): r["verdict"] for r in csv.DictReader((tmp_path / "a" / "comparisons.csv").open())}
    assert verdicts == {("Ours+QAvg (ours-keep: td3.hidden=16)", "QAvg (keep: td3.hidden=16)"): "better",
                        ("Ours+QAvg (ours-keep-1: td3.hidden=32)", "QAvg (keep-1: td3.hidden=32)"): "worse",
                        # the flag swept: each run against the sweep's first of its method
                        ("QAvg (keep-1: td3.hidden=32)", "QAvg (keep: td3.hidden=16)"): "no difference at 95%",
                        ("Ours+QAvg (ours-keep-1: td3.hidden=32)", "Ours+QAvg (ours-keep: td3.hidden=16)"): "worse"}
    # the same configuration under one name in two folders: told apart by their folders
    _run(tmp_path / "b" / "keep", "QAvg", base, td3={"hidden": 16})
    assert main(["report", str(tmp_path / "a" / "keep"), str(tmp_path / "b"), "--out", str(tmp_path / "r"),
                 "--no-plots"]) == 0
    md = (tmp_path / "r" / "report.md").read_text()
    assert "| QAvg (a/keep) |" in md and "| QAvg (b/keep) |" in md and "## Paired comparisons" not in md
    assert main(["report", str(tmp_path / "b" / "keep"), "--no-plots"]) == 0  # one run's folder
    assert "| QAvg |" in (tmp_path / "b" / "keep" / "report.md").read_text()
    capsys.readouterr()


def test_a_report_replaces_only_the_files_that_a_report_wrote(tmp_path, capsys):
    _run(tmp_path / "a" / "qavg", "QAvg", [1.0, 2.0])
    assert main(["report", str(tmp_path / "a"), "--no-plots"]) == 0
    assert main(["report", str(tmp_path / "a"), "--no-plots"]) == 0  # its own files: replaced
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "report.md").write_text("my notes\n")
    capsys.readouterr()
    assert main(["report", str(tmp_path / "a"), "--out", str(mine), "--no-plots"]) == 2
    err = capsys.readouterr().err
    assert err == f"fdrl report: error: out: {mine / 'report.md'} exists and no fdrl report wrote it; name another --out, or move it\n"
    assert (mine / "report.md").read_text() == "my notes\n" and [p.name for p in mine.iterdir()] == ["report.md"]


def test_a_grids_cells_of_one_method_are_compared_with_its_first_and_a_tables_settings_are_not(tmp_path):
    """A grid records its swept values as each cell's setting: its cells of one method form a sweep. A
    paper's table records its conditions (psi, say) there: those are not compared with each other."""
    base = [float(v) for v in range(10)]
    for folder, table, key, values in (("grid", None, "td3.update_order", ("insert-first", "sample-first")),
                                       ("table", 1, "env.obs_noise", (0, 1))):
        for i, value in enumerate(values):
            run = tmp_path / folder / f"c{i}"
            section, field = key.split(".")
            _run(run, "Ours+QAvg", [v + 100 * i for v in base], **{section: {field: value}})
            meta = json.loads((run / "config.json").read_text())
            meta["cell"] = {"table": table, "row": f"Ours+QAvg ({key}={value})", "column": "pendulum",
                            "setting": f"{key}={value}", "paper": None}
            (run / "config.json").write_text(json.dumps(meta))
        assert main(["report", str(tmp_path / folder), "--no-plots"]) == 0
    rows = lambda folder: [(r["variant"], r["baseline"], r["verdict"])
                           for r in csv.DictReader((tmp_path / folder / "comparisons.csv").open())]
    assert rows("grid") == [("Ours+QAvg (td3.update_order=sample-first)", "Ours+QAvg (td3.update_order=insert-first)",
                             "better")]
    assert rows("table") == []
