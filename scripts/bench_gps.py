#!/usr/bin/env python
"""Time one GPS iteration (and the per-iteration evaluation) on a task.

    python scripts/bench_gps.py --task finger --conditions 4 --samples 30 [--json out.json]

Compile time is reported separately; steady-state times are the mean of --repeat
iterations after the first, each ended with block_until_ready."""

from __future__ import annotations

import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from scripts.cli import OneLineParser, positive_int  # noqa: E402


def main(argv=None) -> int:
    parser = OneLineParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="finger")
    parser.add_argument("--conditions", type=positive_int, nargs="+", default=[4])
    parser.add_argument("--samples", type=positive_int, default=30)
    parser.add_argument("--horizon", type=positive_int)
    parser.add_argument("--policy-steps", type=positive_int)
    parser.add_argument("--test-conditions", type=positive_int, default=100)
    parser.add_argument("--repeat", type=positive_int, default=3)
    parser.add_argument("--json")
    args = parser.parse_args(argv)

    import jax
    import jax.numpy as jnp

    import tasks
    from gpsjax import experiment
    from gpsjax.gps import evaluate, gps_iteration

    device = jax.devices()[0].device_kind
    rows = []
    for n in args.conditions:
        overrides = dict(conditions=n, samples=args.samples, T=args.horizon, policy_steps=args.policy_steps)
        run = experiment.build_run("/nonexistent", tasks.get(args.task), 0, overrides, args.test_conditions)
        tests = jnp.asarray(run.test_conditions)
        state = run.state
        began = time.perf_counter()
        state, metrics = gps_iteration(run.problem, state, jax.random.PRNGKey(0))
        jax.block_until_ready(metrics)
        first = time.perf_counter() - began
        began = time.perf_counter()
        jax.block_until_ready(evaluate(run.problem, state, tests))
        first_eval = time.perf_counter() - began
        times, eval_times = [], []
        for i in range(args.repeat):
            began = time.perf_counter()
            state, metrics = gps_iteration(run.problem, state, jax.random.PRNGKey(i + 1))
            jax.block_until_ready(metrics)
            times.append(time.perf_counter() - began)
            began = time.perf_counter()
            jax.block_until_ready(evaluate(run.problem, state, tests))
            eval_times.append(time.perf_counter() - began)
        row = {"task": args.task, "device": device, "conditions": n, "samples": args.samples,
               "T": run.config.T, "policy_steps": run.config.policy_steps,
               "first_iteration_s": first, "iteration_s": sum(times) / len(times),
               "first_evaluation_s": first_eval, "evaluation_s": sum(eval_times) / len(eval_times),
               "compiles": gps_iteration._cache_size()}
        rows.append(row)
        print(json.dumps(row), flush=True)
    print(f"\n| task | device | N x M | T | policy steps | 1st iteration (incl. compile) s | iteration s | evaluation s |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['task']} | {r['device']} | {r['conditions']} x {r['samples']} | {r['T']} | {r['policy_steps']} | "
              f"{r['first_iteration_s']:.1f} | {r['iteration_s']:.3f} | {r['evaluation_s']:.3f} |")
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(rows, handle, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
