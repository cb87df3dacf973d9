#!/usr/bin/env python
"""Train GPS on a thesis task: python scripts/train.py --task finger

Writes metrics, a learning-curve plot, the config and a checkpoint per iteration to
--output (default runs/<task>-seed<seed>); --resume continues from the last checkpoint
and, with the same seed, reproduces an uninterrupted run.
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from scripts.cli import OneLineParser, non_negative_int, positive_float, positive_int  # noqa: E402


def main(argv=None) -> int:
    parser = OneLineParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="finger", help="finger | pointmass (cylinder and cuboid: not yet)")
    parser.add_argument("--iterations", type=positive_int, help="GPS iterations (task default: thesis)")
    parser.add_argument("--seed", type=non_negative_int, default=0)
    parser.add_argument("--conditions", type=positive_int, help="training initial conditions N")
    parser.add_argument("--samples", type=positive_int, help="rollouts per condition M")
    parser.add_argument("--algorithm", choices=("badmm", "mdgps"))
    parser.add_argument("--horizon", type=positive_int, help="control steps T (thesis: 100)")
    parser.add_argument("--test-conditions", type=positive_int, default=100,
                        help="unseen conditions the policy is evaluated on every iteration")
    parser.add_argument("--validation-conditions", type=non_negative_int, default=20,
                        help="held-out conditions that choose the best iteration's policy (saved in "
                             "best/); never trained on, disjoint from the unseen test set; 0: none")
    parser.add_argument("--policy-steps", type=positive_int, help="Adam steps per policy update")
    parser.add_argument("--kl-step", type=positive_float, help="KL step epsilon per time step")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                        help="override any GPSConfig field, e.g. --set init_var=1e-3 (repeatable)")
    parser.add_argument("--output", help="run directory (default runs/<task>-seed<seed>)")
    parser.add_argument("--resume", action="store_true", help="continue the run in --output")
    parser.add_argument("--no-progress", action="store_true", help="print one line per iteration instead")
    parser.add_argument("--compile-cache", metavar="DIR",
                        help="persistent XLA compilation cache, so a rerun with the same shapes skips "
                             "compiling (default $GPSJAX_COMPILE_CACHE or ~/.cache/gpsjax/xla; '' disables)")
    args = parser.parse_args(argv)

    from gpsjax import experiment  # heavy imports after argument checks
    from gpsjax.checkpoint import CheckpointError

    experiment.enable_compile_cache(args.compile_cache)

    output = args.output or os.path.join("runs", f"{args.task}-seed{args.seed}")
    overrides = dict(iterations=args.iterations, conditions=args.conditions, samples=args.samples,
                     algorithm=args.algorithm, T=args.horizon, policy_steps=args.policy_steps,
                     kl_step=args.kl_step)
    try:
        overrides.update(experiment.parse_overrides(args.set))
        run = experiment.build_run(output, args.task, args.seed, overrides, args.test_conditions,
                                   args.validation_conditions)
        start = experiment.prepare_directory(run, args.resume)
    except (experiment.RunError, CheckpointError, ValueError) as error:
        parser.fail(str(error))

    import jax
    from tqdm import tqdm

    print(f"{run.task.name}: {run.iterations} iterations, N={run.config.conditions} x M={run.config.samples}, "
          f"T={run.config.T}, {run.config.algorithm}, device {jax.devices()[0].platform}; writing {output}",
          flush=True)
    headline = run.task.headline
    bar = tqdm(total=run.iterations, initial=start, unit="it", disable=args.no_progress, dynamic_ncols=True)
    rows = experiment.read_metrics(output)
    for row in experiment.iterate(run, start):
        rows.append(row)
        status = {"cost": f"{row['local_cost']:.3g}", "local": f"{row[f'local_{headline}']:.3g}",
                  "seen": f"{row[f'policy_train_{headline}']:.3g}",
                  "unseen": f"{row[f'policy_test_{headline}']:.3g}", "s": f"{row['seconds']:.1f}"}
        if args.no_progress:
            print(f"iteration {row['iteration'] + 1}: " + " ".join(f"{k}={v}" for k, v in status.items()), flush=True)
        else:
            bar.set_postfix(status)
            bar.update(1)
    bar.close()
    print(experiment.summary_table(run.task, rows, output))
    print(f"plot: {os.path.join(output, experiment.PLOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
