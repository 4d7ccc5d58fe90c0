"""A cell's record: resumed rows kept and later ones dropped, returns and summary from the rows, files closed."""
import json
import sys

import pytest

from experiments.metrics_writer import CellRecord
from experiments.run_folder import RunFolder
from tests.helpers import small_config

BYTES = dict(upload_bytes_dense=40, upload_bytes_sparse=24, download_bytes_dense=40, download_bytes_sparse=20)


def _row(r, seed, ret):
    return {"round": r, "seed": seed, "eval_return": ret, **BYTES}


def test_a_resumed_record_keeps_the_earlier_rounds_and_summarises_old_and_new(tmp_path):
    folder = RunFolder(tmp_path / "cell")
    folder.path.mkdir()
    old = [_row(r, s, 10.0 * r + s) for r in range(4) for s in range(2)]  # rounds 0..3, 2 seeds
    folder.metrics_path.write_text("".join(json.dumps(r) + "\n" for r in old))
    config = small_config(rounds=12, seeds=2)
    with CellRecord(folder, seeds=2, start=2) as record:  # resumed at round 2: rounds 2 and 3 are run again
        assert [list(x) for x in record.per_round] == [[0.0, 1.0], [10.0, 11.0]]
        for r in range(2, 12):
            record.add([_row(r, 0, -1.0 * r), _row(r, 1, 2.0 * r)])
        record.flush()
        summary = record.summary(config, {"wall_seconds": 1.5})
    assert [(r["round"], r["seed"]) for r in folder.rows()] == [(r, s) for r in range(12) for s in range(2)]
    assert folder.rows()[4]["eval_return"] == -2.0  # round 2 seed 0 rewritten, not the old 20.0
    # final return: mean of the last 10 rounds (2..11) per seed: -6.5 and 13.0
    assert summary["final_return_seeds"] == [-6.5, 13.0]
    assert summary["final_return_mean"] == pytest.approx(3.25) and summary["final_return_std"] == pytest.approx(9.75)
    assert summary["final_window"] == 10 and summary["wall_seconds"] == 1.5 and summary["rounds"] == 12
    assert summary["upload_bytes_sparse"] == 24 and summary["run_dir"] == str(folder.path)
    assert json.loads(folder.summary_path.read_text()) == summary


def test_a_record_on_another_process_writes_nothing(tmp_path):
    folder = RunFolder(tmp_path / "cell")
    folder.path.mkdir()
    with CellRecord(folder, seeds=1, start=0, primary=False) as record:
        record.add([_row(0, 0, 5.0)])
        summary = record.summary(small_config(rounds=1, seeds=1), {})
    assert summary["final_return_seeds"] == [5.0]
    assert sorted(p.name for p in folder.path.iterdir()) == []


def test_a_writer_that_cannot_open_closes_the_log_it_opened(tmp_path, monkeypatch):
    class Broken:
        def SummaryWriter(self, path):
            raise OSError("no space left on device")

    monkeypatch.setitem(sys.modules, "tensorboardX", Broken())
    opened = []
    real_open = type(tmp_path).open

    def spy(self, mode="r", *a, **kw):
        f = real_open(self, mode, *a, **kw)
        if mode == "a":  # the metrics log (write_text and read_text open files too)
            opened.append(f)
        return f

    monkeypatch.setattr(type(tmp_path), "open", spy)
    folder = RunFolder(tmp_path / "cell")
    folder.path.mkdir()
    with pytest.raises(OSError, match="no space left"):
        CellRecord(folder, seeds=1, start=0, tensorboard=True)
    assert len(opened) == 1 and opened[0].closed


def _scalars(folder):
    """(tag, step, value) of every scalar in the TensorBoard event files under `folder` (TFRecord framing:
    a little-endian uint64 length, its crc, the record, its crc)."""
    import struct

    from tensorboardX.proto import event_pb2  # tensorboardX: a dependency of brax, so always installed

    out = []
    for path in sorted(folder.rglob("events.out.tfevents.*")):
        data, at = path.read_bytes(), 0
        while at < len(data):
            (n,) = struct.unpack("<Q", data[at:at + 8])
            event = event_pb2.Event.FromString(data[at + 12:at + 12 + n])
            out += [(v.tag, event.step, v.simple_value) for v in event.summary.value]
            at += 12 + n + 4
    return out


def test_tensorboard_gets_each_seeds_return_at_its_round_counted_from_one(tmp_path):
    folder = RunFolder(tmp_path / "cell")
    folder.path.mkdir()
    with CellRecord(folder, seeds=2, start=0, tensorboard=True) as record:
        record.add([_row(0, 0, -3.5), _row(0, 1, 4.0)])
        record.add([_row(1, 0, -1.5), _row(1, 1, 6.0)])
    assert sorted(_scalars(folder.path / "tensorboard")) == [
        ("eval_return/seed0", 1, -3.5), ("eval_return/seed0", 2, -1.5),
        ("eval_return/seed1", 1, 4.0), ("eval_return/seed1", 2, 6.0)]
