"""Where a physics step's GPU time goes: bench_sim's closed-loop MJX rollout, run once under
``jax.profiler`` (CUPTI kernel times in a perfetto trace), summarised per kernel family.

  python scripts/profile_sim.py --scenes cylinder cuboid --out prof/   # on a GPU
  python scripts/profile_sim.py --summarise prof/cuboid.perfetto.json.gz

Prints, per scene: device kernels per physics step, their mean duration, device-busy time
per step against the unprofiled batch's time per step (busy close to the wall time means
the device, not the host's launches, sets the pace), the shares of the batched Cholesky
and triangular solves (cuSOLVER potrf, cuBLAS trsm, their batch-pointer set-up, copies)
and of scatter/gather fusions, and the kernel families with the most device time.
"""

from __future__ import annotations

import collections
import glob
import gzip
import json
import math
import numbers
import os
import re
import shutil
import sys
import time
import zlib

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from scripts.cli import OneLineParser, directory_problem, positive_int  # noqa: E402

LINALG = re.compile(r"potrf|trsm|MakeBatchPointers|Memcpy")
SCATTER_GATHER = re.compile(r"scatter|gather")


class MalformedTrace(ValueError):
    """A trace that is not the perfetto JSON ``device_kernels`` reads (a file edited by hand,
    another tool's JSON): its message says what is wrong with it."""


def device_kernels(trace: dict) -> list[dict]:
    """Complete ('X') events of the busiest stream of the first device process, each with a
    name and a duration that is a finite number >= 0 (``summarise`` adds them up), or
    ``MalformedTrace``."""
    if not isinstance(trace, dict) or not isinstance(trace.get("traceEvents"), list):
        raise MalformedTrace("it is not a JSON object with a traceEvents list")
    events = trace["traceEvents"]
    if not all(isinstance(e, dict) for e in events):
        raise MalformedTrace("a trace event is not a JSON object")
    try:
        processes = {e["pid"]: e["args"]["name"] for e in events
                     if e.get("ph") == "M" and e.get("name") == "process_name"}
        devices = [pid for pid, name in processes.items() if "/device:" in name]
        spans = [e for e in events if e.get("ph") == "X" and e.get("pid") in devices]
        streams = collections.Counter((e["pid"], e["tid"]) for e in spans)
    except KeyError as error:
        raise MalformedTrace(f"a process or device event has no {error.args[0]!r}") from None
    except TypeError as error:  # args not an object, a list as a pid
        raise MalformedTrace(f"a process or device event has a field of the wrong type ({error})") from None
    if not spans:
        return []
    busiest = streams.most_common(1)[0][0]
    kernels = [e for e in spans if (e["pid"], e["tid"]) == busiest]
    for e in kernels:
        dur = e.get("dur")
        if not isinstance(e.get("name"), str):
            raise MalformedTrace(f"a device kernel has no name (at ts {e.get('ts')!r})")
        if isinstance(dur, bool) or not isinstance(dur, numbers.Real) or not math.isfinite(dur) or dur < 0:
            raise MalformedTrace(f"kernel {e['name']!r} has duration {dur!r}, not a number >= 0")
    return kernels


def unsummarisable(kernels: list[dict]) -> str | None:
    """Why ``summarise`` cannot divide by these kernels' count and total time, or None."""
    if not kernels:
        return "no device kernels in the trace"
    if not sum(e["dur"] for e in kernels) > 0:
        return "no timed kernels in the trace (every device kernel lasts 0 us)"
    return None


def family(name: str) -> str:
    """Kernel family: the name without instance numbers (``loop_add_fusion.12`` -> ``loop_add_fusion``)."""
    return re.sub(r"\d+", "#", re.sub(r"[._]\d+$", "", name))[:90]


def summarise(kernels: list[dict], physics_steps: int, top: int = 12) -> dict:
    """Per-step counts and times (microseconds) of device kernels; shares in percent."""
    busy = sum(e["dur"] for e in kernels)
    by = collections.defaultdict(lambda: [0, 0.0])
    for e in kernels:
        entry = by[family(e["name"])]
        entry[0] += 1
        entry[1] += e["dur"]
    share = lambda rx: 100.0 * sum(e["dur"] for e in kernels if rx.search(e["name"])) / busy  # noqa: E731
    return dict(
        kernels_per_step=len(kernels) / physics_steps,
        mean_kernel_us=busy / len(kernels),
        busy_us_per_step=busy / physics_steps,
        linalg_percent=share(LINALG),
        scatter_gather_percent=share(SCATTER_GATHER),
        top=[(name, count, dur) for name, (count, dur) in
             sorted(by.items(), key=lambda kv: -kv[1][1])[:top]],
    )


def read_kernels(path: str) -> list[dict]:
    """``device_kernels`` of a gzipped perfetto trace file."""
    with gzip.open(path, "rt") as f:
        return device_kernels(json.load(f))


def print_summary(scene: str, s: dict, wall_us_per_step: float | None = None) -> None:
    wall = f", unprofiled {wall_us_per_step:.0f} us/step" if wall_us_per_step else ""
    print(f"{scene}: {s['kernels_per_step']:.0f} device kernels per physics step, mean "
          f"{s['mean_kernel_us']:.2f} us; busy {s['busy_us_per_step']:.0f} us/step{wall}; "
          f"Cholesky/trsm/pointers/copies {s['linalg_percent']:.0f} % of busy, scatter/gather "
          f"fusions {s['scatter_gather_percent']:.0f} %")
    for name, count, dur in s["top"]:
        print(f"  {dur / 1e3:8.2f} ms {count:7d} x {dur / count:6.2f} us  {name}")


def profile(scene: str, N: int, M: int, T: int, substeps: int, out: str) -> None:
    import jax
    import numpy as np

    from gpsjax.allegro import hand
    from scripts import bench_sim

    mj_model, mjx_model = hand.load_hand(hand.scene_path(scene))
    rng = np.random.default_rng(0)
    conds = np.repeat(bench_sim.conditions(mj_model, scene, N, rng), M, axis=0)
    K, k, noise = bench_sim.controller(scene, T, 32, 0.01, N * M, rng)
    compiled, args, _ = bench_sim.compile_mjx(mj_model, mjx_model, conds, K, k, noise, substeps)
    t0 = time.perf_counter()
    jax.block_until_ready(compiled(*args))
    steps = T * substeps
    wall_us = (time.perf_counter() - t0) * 1e6 / steps
    log_dir = os.path.join(out, f"{scene}-trace")
    with jax.profiler.trace(log_dir, create_perfetto_trace=True):
        jax.block_until_ready(compiled(*args))
    traces = glob.glob(os.path.join(log_dir, "**", "perfetto_trace.json.gz"), recursive=True)
    if not traces:
        print(f"{scene}: the profiler wrote no perfetto trace", file=sys.stderr)
        return
    path = os.path.join(out, f"{scene}.perfetto.json.gz")
    shutil.copy(traces[0], path)
    kernels = read_kernels(path)
    reason = unsummarisable(kernels)
    if reason:
        print(f"{scene}: {reason} ({jax.default_backend()} run); unprofiled {wall_us:.0f} us/step")
        return
    print_summary(scene, summarise(kernels, steps), wall_us)


def out_problem(out: str, scenes: list[str]) -> str | None:
    """Why --out cannot take the scenes' traces, or None: asked before the first compile. An
    earlier run's trace is not overwritten, nor its trace directory added to (``profile``
    would then summarise whichever of the two traces it found first)."""
    if os.path.isdir(out):
        for scene in scenes:
            for name in (f"{scene}.perfetto.json.gz", f"{scene}-trace"):
                if os.path.exists(os.path.join(out, name)):
                    return f"{os.path.join(out, name)} already exists (an earlier profile); choose another --out"
    return directory_problem("--out", out, "trace")


def main(argv=None) -> int:
    p = OneLineParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenes", nargs="+", default=["cylinder", "cuboid"],
                   choices=["finger", "cylinder", "cuboid"])
    p.add_argument("--N", type=positive_int, default=4)
    p.add_argument("--M", type=positive_int, default=30)
    p.add_argument("--T", type=positive_int, default=10, help="control steps (keep the trace small)")
    p.add_argument("--substeps", type=positive_int, default=10)
    p.add_argument("--out", default="profile-sim", help="directory for the traces")
    p.add_argument("--summarise", nargs="+", metavar="TRACE", default=None,
                   help="only summarise existing perfetto traces (T x substeps physics steps each)")
    a = p.parse_args(argv)
    steps = a.T * a.substeps
    if a.summarise:
        read = []  # every trace read before the first summary, so a bad one is refused up front
        for path in a.summarise:
            try:
                kernels = read_kernels(path)
            except MalformedTrace as err:
                p.fail(f"trace {path} is malformed: {err}")
            except (OSError, EOFError, zlib.error, ValueError) as err:  # not gzip, cut short, not JSON
                p.fail(f"cannot read trace {path}: {err}")
            reason = unsummarisable(kernels)
            if reason:
                p.fail(f"{path}: {reason}")
            read.append((path, kernels))
        for path, kernels in read:
            print_summary(os.path.basename(path), summarise(kernels, steps))
        return 0
    problem = out_problem(a.out, a.scenes)
    if problem:
        p.fail(problem)
    os.makedirs(a.out, exist_ok=True)
    for scene in a.scenes:
        profile(scene, a.N, a.M, a.T, a.substeps, a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
