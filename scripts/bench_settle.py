"""What a contact task's settle costs the rollout program: the compile and the run of one
batched policy rollout with the task's settle inside its reset, and with none.

    python scripts/bench_settle.py                       # cylinder, the backend's solver loop
    python scripts/bench_settle.py --task cuboid --solver-loop unrolled --horizon 100

The cylinder (30 control steps) and the cuboid (20) settle their fingers onto the object
in every ``env.reset``, so each rollout program holds a second copy of the physics step
and runs its settle before the T control steps. One ``jax.jit`` of ``rollout_policy``
(zero actions) per setting, lowered and compiled ahead of time; the run is the best of
``--repeat`` after a first call. docs/performance.md has the figures and what they say.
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
    args = parser.parse_args(argv)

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


if __name__ == "__main__":
    sys.exit(main())
