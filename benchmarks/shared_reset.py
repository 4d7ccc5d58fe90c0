"""What the shared reset conditional saves: `DynamicEnv.step` vmapped over a batch of clients, with every
client resetting on every step (selected where done) against the clients skipping the reset together on
steps where none is done (`reset_axis`, what the unsharded round and `fdrl bench-envs` run).

    python benchmarks/shared_reset.py [--tasks halfcheetah,hopper] [--batches 5,64] [--steps 100]

Both programs step the same environments with the same random actions (`experiments.bench_envs`); the
script checks that their returns agree, then times them in alternation, one call each per repeat after a
warm-up, so that both see the same machine load. Prints the median ms per step, its spread ((max - min) /
median over the repeats) and the ratio of the medians. From a fresh reset,
halfcheetah (no termination) ends no episode within 1,000 steps: the best case; hopper falls within
tens of steps under random actions, often on different steps for different clients.
"""
from __future__ import annotations

import argparse
import time

import jax
import numpy as np

import envs
from experiments.bench_envs import make_stepper
from experiments.timing import median_spread
from fdrl_jax.config import EnvConfig


def compare(task: str, batch: int, steps: int, repeats: int) -> dict:
    env = envs.make_env(task, EnvConfig())
    calls = {shared: jax.jit(make_stepper(env, batch, steps, shared)) for shared in (True, False)}
    key = jax.random.key(0)
    totals = {shared: float(jax.block_until_ready(f(key))[0]) for shared, f in calls.items()}  # also the warm-up
    np.testing.assert_allclose(totals[True], totals[False], rtol=1e-5)
    times = {True: [], False: []}
    for i in range(repeats):
        for shared, f in calls.items():
            t0 = time.perf_counter()
            jax.block_until_ready(f(jax.random.key(i + 1)))
            times[shared].append(time.perf_counter() - t0)
    (every, every_spread), (shared, shared_spread) = (median_spread(times[s]) for s in (False, True))
    return {"task": task, "batch": batch, "per_client_ms": 1e3 * every / steps, "per_client_spread": every_spread,
            "shared_ms": 1e3 * shared / steps, "shared_spread": shared_spread, "ratio": every / shared}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", default="halfcheetah,hopper")
    parser.add_argument("--batches", default="5,64")
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    print(f"{jax.devices()[0].device_kind}, jax {jax.__version__}")
    for task in args.tasks.split(","):
        for batch in (int(b) for b in args.batches.split(",")):
            r = compare(task, batch, args.steps, args.repeats)
            print(f"{task:>12} batch {batch:5d}: every step {r['per_client_ms']:8.3f} ms "
                  f"(spread {r['per_client_spread']:.0%}), shared {r['shared_ms']:8.3f} ms "
                  f"(spread {r['shared_spread']:.0%}) per step: {r['ratio']:.2f}x")


if __name__ == "__main__":
    main()
