"""`fdrl bench --pieces`: where a client-update's time goes, piece by piece, on the device.

Each piece of the roofline model (experiments/roofline.py: env step, acting, critic update, actor update,
target update, AM's meta-gradient, drop/grow) is timed on its own: vmapped over K clients, each with its
own state, looped `iters` times in one jitted call with its carry donated, as the round does. The
schedule-weighted sum of the pieces is set beside the measured full step; the difference is what the
pieces leave out (replay sampling, the schedule's conditionals, key splitting, metrics) plus the fusion
the full step gains or loses across piece boundaries. Each piece also gets its achieved bandwidth under
both byte counts (compulsory and XLA's kernel operands), so a piece far under the card's bandwidth on
both is bound by something else (launches, latency, the solver's while loops).
"""
from __future__ import annotations

import collections
import glob

import jax
import jax.numpy as jnp

from envs.dynamic import DynamicEnv
from fdrl_jax.config import Config
from fdrl_jax.sharding import CLIENTS
from experiments.roofline import update_cost, update_pieces
from experiments.timing import median_spread, timed_calls


def piece_loop(step, carry, clients: int, iters: int):
    """(compiled loop, its carry): `step` vmapped over `clients` copies of `carry`, run `iters` times in
    one jitted call with the carry donated, as the round runs it."""
    batched = jax.tree.map(lambda x: jnp.broadcast_to(x, (clients, *x.shape)).copy(), carry)
    vmapped = jax.vmap(step, axis_name=CLIENTS)  # named as the round names it (the env's shared reset)
    loop = jax.jit(lambda c: jax.lax.fori_loop(0, iters, lambda _, c: vmapped(c), c), donate_argnums=0)
    return loop.lower(batched).compile(), batched


def loop_seconds(step, carry, clients: int, iters: int, repeats: int, trace: str | None = None) -> float:
    """Median seconds of one iteration of `step` over `clients` clients; `trace`: a folder for a
    jax.profiler trace of one more call."""
    compiled, batched = piece_loop(step, carry, clients, iters)

    def call():  # the donated carry is threaded from call to call
        nonlocal batched
        batched = compiled(batched)
        return batched

    seconds = median_spread(timed_calls(call, repeats))[0] / iters
    if trace is not None:
        with jax.profiler.trace(trace):
            jax.block_until_ready(call())
    return seconds


def _self_times(events):
    """(name, its own ns) per event of one trace line: its duration less that of the events nested in it
    (a host thread's Python frames nest; a device stream's kernels do not), so the times add up."""
    events = sorted(events, key=lambda e: (e.start_ns, -e.duration_ns))
    own, open_ = [e.duration_ns for e in events], []  # open_: indices of the enclosing events
    for i, ev in enumerate(events):
        while open_ and events[open_[-1]].end_ns <= ev.start_ns:
            open_.pop()
        if open_:
            own[open_[-1]] -= ev.duration_ns
        open_.append(i)
    return [(ev.name, ns) for ev, ns in zip(events, own)]


def trace_lines(folder: str, iters: int, top: int = 40, device_only: bool | None = None) -> dict:
    """Per line of the jax.profiler trace in `folder` (a host thread or a device stream): its busy ms and
    events per iteration of a loop of `iters`, and its `top` events by their own time (name, ms, count per
    iteration). `device_only` (default: on a GPU) reads the device's planes alone."""
    path = glob.glob(f"{folder}/**/*.xplane.pb", recursive=True)[0]
    data = jax.profiler.ProfileData.from_file(path)
    device_only = jax.default_backend() == "gpu" if device_only is None else device_only
    lines = {}
    for plane in data.planes:
        if device_only and "gpu" not in plane.name.lower():
            continue
        for line in plane.lines:
            agg = collections.defaultdict(lambda: [0, 0])
            for name, self_ns in _self_times(line.events):
                if "profiler.py" in name:  # the trace's own start and stop
                    continue
                agg[name][0] += self_ns
                agg[name][1] += 1
            if agg:
                ranked = sorted(agg.items(), key=lambda kv: -kv[1][0])[:top]
                lines[f"{plane.name} | {line.name}"] = {
                    "ms_per_iter": sum(v[0] for v in agg.values()) / 1e6 / iters,
                    "events_per_iter": sum(v[1] for v in agg.values()) / iters,
                    "top": [(name[:160], ns / 1e6 / iters, n / iters) for name, (ns, n) in ranked]}
    return lines


def profile_pieces(config: Config, env: DynamicEnv, clients: int, iters: int = 20, repeats: int = 3,
                   cost: dict | None = None) -> dict:
    """Per piece: seconds per call over `clients` clients, its weight, and the bytes and FLOPs of one call.
    `cost`: `update_cost(config, env)` where the caller has it already."""
    cost = update_cost(config, env) if cost is None else cost
    rows = {}
    for name, (step, carry, weight) in update_pieces(config, env).items():
        seconds = loop_seconds(step, carry, clients, iters, repeats)
        piece = cost["pieces"][name]
        rows[name] = {"weight": weight, "s_per_call": seconds, "weighted_s": weight * seconds,
                      "compulsory_GB_s": clients * piece["bytes"] / seconds / 1e9,
                      "kernel_GB_s": clients * piece["kernel_bytes"] / seconds / 1e9,
                      "TFLOP_s": clients * piece["flops"] / seconds / 1e12}
    return {"task": config.task, "label": config.label, "clients": clients, "pieces": rows,
            "sum_s_per_step": sum(r["weighted_s"] for r in rows.values()), "device": jax.devices()[0].device_kind}


def profile_table(profile: dict, measured_s_per_step: float | None):
    from rich.table import Table

    total = profile["sum_s_per_step"]
    table = Table(title=f"{profile['label']} {profile['task']} K={profile['clients']}: time per local step, "
                        f"piece by piece, on {profile['device']}")
    for col in ("piece", "runs per step", "ms per call", "ms per step", "share", "GB/s compulsory", "GB/s kernel",
                "TFLOP/s"):
        table.add_column(col, justify="right")
    for name, r in profile["pieces"].items():
        table.add_row(name, f"{r['weight']:g}", f"{1e3 * r['s_per_call']:.3f}", f"{1e3 * r['weighted_s']:.3f}",
                      f"{r['weighted_s'] / total:.0%}", f"{r['compulsory_GB_s']:,.0f}", f"{r['kernel_GB_s']:,.0f}",
                      f"{r['TFLOP_s']:.1f}")
    table.add_row("sum of pieces", "", "", f"{1e3 * total:.3f}", "100%", "", "", "")
    if measured_s_per_step is not None:
        table.add_row("full step (measured)", "", "", f"{1e3 * measured_s_per_step:.3f}",
                      f"{measured_s_per_step / total:.0%}", "", "", "")
    return table
