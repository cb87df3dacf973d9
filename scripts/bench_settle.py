"""What a contact task's settle costs the rollout program: the compile and the run of one
batched policy rollout with the task's settle inside its reset, and with none.

    python scripts/bench_settle.py                       # cylinder, the backend's solver loop
    python scripts/bench_settle.py --task cuboid --solver-loop unrolled --horizon 100
    python scripts/bench_settle.py --loop --conditions 4 --samples 30 --horizon 100

The cylinder (30 control steps) and the cuboid (20) settle their fingers onto the object
in every ``env.reset``, so each rollout program holds a second copy of the physics step
and runs its settle before the T control steps. One ``jax.jit`` of ``rollout_policy``
(zero actions) per setting, lowered and compiled ahead of time; the run is the best of
``--repeat`` after a first call. docs/performance.md has the figures and what they say.

``--loop`` times what the training loop runs instead: its one program per iteration
(``gps_iteration_evaluating`` on the task's run at N x M, T, with the 100 unseen and 20
validation conditions), once with the conditions' initial states simulated beforehand
(``experiment.settled``, the loop's default) and once resetting them inside, in one
process: both programs lowered, then compiled at the same time (two threads; each
compile's seconds are its own wall clock while the other compiles too), then run
alternately ``--repeat`` times after a first call each, so that both see the same
machine; the settle program's compile and run are reported apart.
"""

from __future__ import annotations

import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from scripts.cli import OneLineParser, positive_int  # noqa: E402

SETTLED_TASKS = ("cylinder", "cuboid")


def main(argv=None) -> int:
    parser = OneLineParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", choices=SETTLED_TASKS, default="cylinder")
    parser.add_argument("--solver-loop", choices=("auto", "while", "unrolled"), default="auto",
                        help="MJX's solver loop (auto: the while loop on a CPU, unrolled on a GPU for these scenes)")
    parser.add_argument("--conditions", type=positive_int, default=4)
    parser.add_argument("--samples", type=positive_int, default=2)
    parser.add_argument("--horizon", type=positive_int, default=10, help="control steps T")
    parser.add_argument("--repeat", type=positive_int, default=2)
    parser.add_argument("--loop", action="store_true",
                        help="time the training loop's iteration program with the settle simulated once and inside")
    parser.add_argument("--policy-steps", type=positive_int, help="Adam steps per S-step in --loop (task default)")
    args = parser.parse_args(argv)
    if args.loop:
        return loop_main(args)

    import importlib

    import jax
    import jax.numpy as jnp

    import tasks
    from gpsjax.core import rollout

    task, module = tasks.get(args.task), importlib.import_module(f"tasks.{args.task}")
    conditions = jnp.asarray(task.fresh_conditions(0, args.conditions), jnp.float32)
    print(f"{args.task}, {jax.devices()[0].device_kind}, N x M = {args.conditions} x {args.samples}, "
          f"T = {args.horizon}, solver loop {args.solver_loop}, best of {args.repeat}", flush=True)
    print("| settle (control steps) | compile s | run s | while loops in the HLO |\n|---|---|---|---|")
    for settle in (module.SETTLE_STEPS, 0):
        env = module.make_env(settle_steps=settle, solver_loop=args.solver_loop)
        noise = jnp.zeros((args.conditions, args.samples, args.horizon, env.dU), jnp.float32)
        program = jax.jit(lambda c, n: rollout.rollout_policy(env, c, lambda o: jnp.zeros(env.dU, o.dtype), n).X)
        lowered = program.lower(conditions, noise)
        began = time.perf_counter()
        compiled = lowered.compile()
        compile_seconds = time.perf_counter() - began
        jax.block_until_ready(compiled(conditions, noise))
        runs = []
        for _ in range(args.repeat):
            began = time.perf_counter()
            jax.block_until_ready(compiled(conditions, noise))
            runs.append(time.perf_counter() - began)
        print(f"| {settle} | {compile_seconds:.1f} | {min(runs):.3f} | {compiled.as_text().count(' while(')} |",
              flush=True)
    return 0


def loop_main(args) -> int:
    """--loop: the training loop's iteration program with and without the settle inside."""
    import concurrent.futures

    import jax
    import numpy as np

    import tasks
    from gpsjax.iteration import gps
    from gpsjax.run import experiment

    overrides = {"conditions": args.conditions, "samples": args.samples, "T": args.horizon, "iterations": 1}
    if args.policy_steps:
        overrides["policy_steps"] = args.policy_steps
    run = experiment.build_run("/nonexistent", tasks.get(args.task), 0, overrides, 100, validation_conditions=20)
    problem, tests = experiment.loop_inputs(run, settle_once=False)
    print(f"{args.task}, {jax.devices()[0].device_kind}, N x M = {args.conditions} x {args.samples}, "
          f"T = {args.horizon}, {tests.shape[0]} evaluation conditions, the loop's iteration program", flush=True)
    print("the settle...", flush=True)
    began = time.perf_counter()
    problem, starts = jax.block_until_ready(experiment.settled(problem, tests))
    settle_seconds = time.perf_counter() - began
    key = jax.random.PRNGKey(0)
    program = jax.jit(gps._gps_iteration_evaluating)
    variants = {"settled once": (problem, starts), "settle inside": (run.problem, tests)}
    print(f"  {time.perf_counter() - began:.1f} s; tracing the two iteration programs...", flush=True)
    lowered = {name: program.lower(p, run.state, key, t) for name, (p, t) in variants.items()}
    print("compiling them, at the same time...", flush=True)

    def compile_timed(item):
        name, low = item
        began = time.perf_counter()
        compiled = low.compile()
        return name, compiled, time.perf_counter() - began

    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        compiled = {name: (c, s) for name, c, s in pool.map(compile_timed, lowered.items())}
    print("running them alternately...", flush=True)
    runs = {name: [] for name in variants}
    for name, (p, t) in variants.items():  # a first call each
        jax.block_until_ready(compiled[name][0](p, run.state, key, t))
    for i in range(args.repeat):
        for name, (p, t) in variants.items():
            began = time.perf_counter()
            jax.block_until_ready(compiled[name][0](p, run.state, jax.random.PRNGKey(i + 1), t))
            runs[name].append(time.perf_counter() - began)
    print(f"the settle, once before training: {settle_seconds:.1f} s for the training and the evaluation "
          f"conditions in one batch, its compile included")
    print("| iteration program | compile s (the two at once) | run s: mean / min / max |\n|---|---|---|")
    for name in variants:
        times = np.asarray(runs[name])
        print(f"| {name} | {compiled[name][1]:.1f} | {times.mean():.3f} / {times.min():.3f} / {times.max():.3f} |",
              flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
