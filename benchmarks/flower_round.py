"""A round through Flower against the compiled round, on this machine, and the bytes of a round.

    python benchmarks/flower_round.py [--flags "--task pendulum --method Ours+QAvg --clients 2 --td3.warmup-steps 100"]
                                      [--rounds 5] [--out flower_round.json]

The compiled round: `make_program` of the configuration (one run), one round per call, timed after a
warm-up call (median over `--rounds` calls). Through Flower, on both paths of a message (its node's warm
worker, and the ClientApp process Flower starts for it: `fdrl_jax/flower/worker.py`): a SuperLink and K
SuperNodes on loopback (`experiments/flower_local.py`), one `flwr run` to fill JAX's compilation cache,
then a run of `--rounds` rounds whose per-round wall times the ServerApp records (median), and the split
of one client's message (median seconds): `deliver`, from the server's push to the start of the
ClientApp process (Flower: the SuperNode's pull, its SuperExec starting the process); `start`, from
there to the app's code (Python, Flower, loading the app); `setup`, the client's programs (imports and building them, where not warm);
`state`, restoring its state; `work`, adopting, evaluating and training (tracing and reading the
compilation cache, where not warm); `keep`, storing its state; `exchange`, the rest of the app's code
(handing the message to the worker and back, decoding and encoding); `return`, from the reply to its
arrival at the server (Flower). Bytes per client and round:
dense, fdrl_jax's sparse count, and what the Flower app sent.
"""
from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import jax

from experiments.cli import run_config
from experiments.flower_local import LocalFederation
from fdrl_jax import make_program


def compiled_round_s(config, rounds: int) -> float:
    program = make_program(config.replace(seeds=1, chunk_rounds=1, rounds=rounds + 1))
    state = program.init(*program.init_args)
    state, metrics = program.chunk(state, 0)  # compile and warm up
    jax.block_until_ready(metrics)
    times = []
    for r in range(1, rounds + 1):
        t0 = time.perf_counter()
        state, metrics = program.chunk(state, r)
        jax.block_until_ready(metrics)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


PATHS = {"worker": "1", "process per message": "0"}  # FDRL_FLOWER_WORKER of the SuperNodes' ClientApps
PARTS = ("deliver", "start", "setup", "state", "work", "keep", "exchange", "return")


def flower_rows(flags: str, rounds: int, folder: Path, nodes: int, worker: str) -> list[dict]:
    env = {"FDRL_COMPILE_CACHE": str(folder / "xla"), "FDRL_FLOWER_WORKER": worker,
           "FDRL_WORKER_DIR": str(folder / "workers")}
    with LocalFederation(nodes, folder / f"fed{worker}", env=env) as fed:
        for name, n in (("warm", 2), ("timed", rounds)):
            out = folder / f"{name}{worker}"
            done = fed.run({"flags": f"{flags} --rounds {n}", "out": str(out), "reply-timeout": 900})
            if done.returncode != 0 or not (out / "status.json").exists():
                raise SystemExit(f"flwr run failed:\n{done.output[-3000:]}")
    return [json.loads(line) for line in (folder / f"timed{worker}" / "metrics.jsonl").read_text().splitlines()]


def message_split(rows: list[dict]) -> dict[str, float]:
    """Median seconds of each part of a client's message over the rounds and clients (the first round's
    messages, which start the workers, left out where there are more)."""
    rows = rows[1:] if len(rows) > 1 else rows
    return {part: statistics.median(x for r in rows for x in r["client_seconds"].get(part, []) if x is not None)
            for part in PARTS if any(r["client_seconds"].get(part) for r in rows)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--flags", default="--task pendulum --method Ours+QAvg --clients 2 --td3.warmup-steps 100")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    config = run_config(args.flags.split())
    compiled = compiled_round_s(config, args.rounds)
    paths = {}
    with tempfile.TemporaryDirectory() as tmp:
        for path, worker in PATHS.items():
            rows = flower_rows(args.flags, args.rounds, Path(tmp), config.clients, worker)
            paths[path] = {"s_per_round": statistics.median(r["wall_s"] for r in rows), "split": message_split(rows)}
    last = rows[-1]
    result = {
        "flags": args.flags, "rounds": args.rounds, "device": str(jax.devices()[0]), "compiled_s_per_round": compiled,
        "flower": paths,
        "upload_bytes_per_client": {k: last[f"upload_bytes_{k}"][0] for k in ("dense", "sparse", "sent")},
        "download_bytes_per_client": {k: last[f"download_bytes_{k}"] for k in ("dense", "sparse", "sent")},
    }
    print(f"{args.flags}, {args.rounds} rounds, {result['device']}")
    print(f"  compiled round {compiled:.3f} s")
    for path, p in paths.items():
        split = ", ".join(f"{part} {s:.3f}" for part, s in p["split"].items())
        print(f"  through Flower, {path}: {p['s_per_round']:.2f} s per round ({p['s_per_round'] / compiled:.1f}x); "
              f"one message, s: {split}")
    for way in ("upload", "download"):
        b = result[f"{way}_bytes_per_client"]
        print(f"  {way} per client and round: dense {b['dense']:.0f} B, sparse (fdrl_jax's count) "
              f"{b['sparse']:.0f} B, sent {b['sent']:.0f} B")
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
