"""The paper's claims held against a report's runs (experiments/verdicts.py): which cells each claim pairs,
its reading against the paper's direction, and the reading of each table."""
import csv
import json

import numpy as np

from experiments.cli import main
from experiments.presets import paper_results
from experiments.verdicts import table_reading

BASE = [100.0 + 3 * i for i in range(10)]


def _cell_run(root, table, task, label, setting, seeds, rounds=3, suffix="", **config):
    """A finished run folder of a preset cell, with the paper's figure as `fdrl table` records it."""
    name = f"t{table}-{task}-{label.lower()}{'-' + setting.replace('=', '') if setting else ''}{suffix}"
    folder = root / name
    folder.mkdir(parents=True)
    paper = paper_results().get((table, task, label, setting))
    config = {"task": task, "method": label.split("+")[-1].lower(), "seeds": len(seeds), "rounds": rounds,
              "clients": 5, "local_steps": None, **config}  # the task's period, resolved in the record beside it
    cell = {"table": table, "row": f"{label} ({setting})" if setting else label, "column": task,
            "setting": setting, "paper": list(paper) if paper else None}
    (folder / "config.json").write_text(json.dumps({"config": config, "label": label, "cell": cell,
                                                                   "local_steps": 20}))
    rows = [{"round": r, "seed": s, "eval_return": v} for r in range(rounds) for s, v in enumerate(seeds)]
    (folder / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (folder / "summary.json").write_text(json.dumps({
        "final_return_seeds": list(seeds), "final_return_mean": float(np.mean(seeds)),
        "final_return_std": float(np.std(seeds)), "rounds": rounds, "wall_seconds": 1.0, "final_window": rounds}))


def _shifted(d):
    return [v + d for v in BASE]


def test_each_table_holds_the_paper_s_pairs_and_reads_them_against_its_direction(tmp_path, capsys):
    runs = [
        # Table 2: the paper has Ours+X above X for both; ours agrees for SCCD and goes the other way for FedKL
        (2, "pendulum", "SCCD", "", BASE), (2, "pendulum", "Ours+SCCD", "", _shifted(50)),
        (2, "pendulum", "FedKL", "", BASE), (2, "pendulum", "Ours+FedKL", "", _shifted(-50)),
        (2, "pendulum", "Ours+FRD", "", BASE),  # no FRD run
        # Table 3 without its own X: X is Table 2's; the paper has ST+ and AM+ below X, Ours+ above all three
        (2, "cartpole", "SCCD", "", BASE), (3, "cartpole", "ST+SCCD", "", _shifted(-50)),
        (3, "cartpole", "AM+SCCD", "", BASE[::-1]), (3, "cartpole", "Ours+SCCD", "", _shifted(50)),
        # Table 4: the paper's return falls from 50% to 70% sparsity; the 90% run has another schedule
        (4, "pendulum", "Ours+SCCD", "sparsity=0.5", BASE), (4, "pendulum", "Ours+SCCD", "sparsity=0.7", _shifted(-40)),
    ]
    for table, task, label, setting, seeds in runs:
        _cell_run(tmp_path / "runs", table, task, label, setting, seeds)
    _cell_run(tmp_path / "runs", 4, "pendulum", "Ours+SCCD", "sparsity=0.9", BASE, rounds=5)
    assert main(["report", str(tmp_path / "runs"), "--no-plots", "--iqm"]) == 0
    capsys.readouterr()
    held = {(int(r["table"]), r["task"], r["variant"], r["baseline"]): (r["verdict"], r["reading"])
            for r in csv.DictReader((tmp_path / "runs" / "verdicts.csv").open())}
    assert held == {
        (2, "pendulum", "Ours+SCCD", "SCCD"): ("better", "reproduced"),
        (2, "pendulum", "Ours+FedKL", "FedKL"): ("worse", "contradicted"),
        (3, "cartpole", "ST+SCCD", "SCCD"): ("worse", "reproduced"),
        (3, "cartpole", "AM+SCCD", "SCCD"): ("no difference at 95%", "inconclusive"),
        (3, "cartpole", "Ours+SCCD", "SCCD"): ("better", "reproduced"),
        (3, "cartpole", "Ours+SCCD", "ST+SCCD"): ("better", "reproduced"),
        (3, "cartpole", "Ours+SCCD", "AM+SCCD"): ("better", "reproduced"),
        (4, "pendulum", "Ours+SCCD (sparsity=0.7)", "Ours+SCCD (sparsity=0.5)"): ("worse", "reproduced"),
    }
    md = (tmp_path / "runs" / "report.md").read_text()
    assert "### Table 2: Gym tasks: not reproduced" in md  # one each way
    assert "### Table 3: ablation of ST and AM: reproduced" in md
    assert "5 claims: 4 reproduced, 0 contradicted, 1 inconclusive" in md
    assert "Budget: cartpole: 10 seeds, 5 clients, 3 rounds × 20 steps." in md
    # the paper's figures and ours, side by side: SCCD 148.15 in Table 2, Ours+SCCD 159.77 in Table 3
    ours = f"{np.mean(BASE):.2f} ± {np.std(BASE):.2f} → {np.mean(BASE) + 50:.2f} ± {np.std(BASE):.2f}"
    assert f"| cartpole | Ours+SCCD | SCCD | 148.15 → 159.77 | {ours} | " in md
    assert "- Table 2, Ours+FRD on pendulum: no run of FRD to hold it against" in md
    assert ("- Table 4, Ours+SCCD (sparsity=0.9) on pendulum: not held against Ours+SCCD (sparsity=0.5), their "
            "settings differ in rounds") in md


def test_in_a_sweep_each_claim_holds_the_run_of_its_own_settings(tmp_path, capsys):
    for hidden, gain in ((16, 50), (32, -50)):
        _cell_run(tmp_path, 2, "cartpole", "FRD", "", BASE, suffix=f"-h{hidden}", td3={"hidden": hidden})
        _cell_run(tmp_path, 2, "cartpole", "Ours+FRD", "", _shifted(gain), suffix=f"-h{hidden}", td3={"hidden": hidden})
    assert main(["report", str(tmp_path), "--no-plots"]) == 0
    capsys.readouterr()
    held = sorted((r["variant"], r["baseline"], r["reading"]) for r in csv.DictReader((tmp_path / "verdicts.csv").open()))
    assert held == [("Ours+FRD (t2-cartpole-ours+frd-h16: td3.hidden=16)", "FRD (t2-cartpole-frd-h16: td3.hidden=16)",
                     "reproduced"),
                    ("Ours+FRD (t2-cartpole-ours+frd-h32: td3.hidden=32)", "FRD (t2-cartpole-frd-h32: td3.hidden=32)",
                     "contradicted")]


def test_a_table_is_reproduced_only_without_contradiction_and_with_half_its_claims():
    class C:
        def __init__(self, reading):
            self.reading = reading

    read = lambda *rs: table_reading([C(r) for r in rs])
    assert read("reproduced", "inconclusive") == "reproduced"
    assert read("reproduced", "inconclusive", "inconclusive") == "inconclusive"
    assert read("reproduced", "reproduced", "contradicted") == "inconclusive"
    assert read("reproduced", "contradicted") == "not reproduced"
    assert read("inconclusive", "contradicted") == "not reproduced"
    assert read("inconclusive") == "inconclusive"
