#!/usr/bin/env python
"""How far a run's solutions carry: its local controllers and policy from shifted starts.
python scripts/sensitivity.py RUN_DIR --column 9 --offsets=-0.004,-0.002,0,0.002,0.004

Each training condition of the run is shifted in one condition value (``--column``: its
index among the task's condition values, as evaluate.py's ``c0``, ``c1``, ... columns;
e.g. 9 is the cylinder's object-frame y, 8 its x) by each offset, and the condition's own
local controller (noise-free: its mean action, which feeds back on the state, so a
shifted start is what it was built to correct) and the global policy are rolled out from
each shifted start. The table gives the task's headline metric of every rollout: a local
controller whose error grows fast with the offset solved its condition with a move that
only works from there (thesis 5.2's flicks), and a policy trained on four such moves has
no smooth solution to interpolate between them.

--csv FILE writes one row per (condition, offset, actor) with every metric, to a new file.
"""

from __future__ import annotations

import argparse
import math
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from scripts.cli import (OneLineParser, add_compile_cache_argument, load_run_or_fail,  # noqa: E402
                         new_file_problem, non_negative_int, run_directory, write_new_csv)


def float_list(text: str) -> list[float]:
    parts = [part.strip() for part in text.split(",") if part.strip()]
    try:
        values = [float(part) for part in parts]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of numbers") from None
    if not values:
        raise argparse.ArgumentTypeError("give at least one offset")
    bad = [part for part, value in zip(parts, values) if not math.isfinite(value)]
    if bad:  # a start shifted by nan or inf diverges, which the table would blame on the controller
        raise argparse.ArgumentTypeError(f"offsets must be finite numbers, got {', '.join(bad)}")
    return values


def shifted_conditions(training, column: int, offsets):
    """training [N, dC] -> [N * len(offsets), dC]: condition i shifted by offsets[j] in
    ``column`` at row i * len(offsets) + j."""
    import numpy as np

    training = np.asarray(training, np.float32)
    rows = np.repeat(training, len(offsets), axis=0)
    rows[:, column] += np.tile(np.asarray(offsets, np.float32), len(training))
    return rows


def main(argv=None) -> int:
    parser = OneLineParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=run_directory)
    parser.add_argument("--column", type=non_negative_int, required=True,
                        help="index of the condition value to shift (evaluate.py's cN columns)")
    parser.add_argument("--offsets", type=float_list, required=True,
                        help="comma-separated shifts of that value, in its own unit (m, rad)")
    parser.add_argument("--best", action="store_true", help="the best validation iteration's policy (best/)")
    parser.add_argument("--csv", metavar="FILE", help="also write every rollout's metrics to this new file")
    add_compile_cache_argument(parser)
    args = parser.parse_args(argv)
    problem = new_file_problem("--csv", args.csv)  # before the rollouts, which the file would be lost after
    if problem:
        parser.fail(problem)

    import jax
    import jax.numpy as jnp
    import numpy as np

    from gpsjax.iteration.gps import rollout_rows
    from gpsjax.run import experiment

    run = load_run_or_fail(parser, args.run_dir, args.best, args.compile_cache)
    training = np.asarray(run.problem.conditions)
    N, dC = training.shape
    if args.column >= dC:
        parser.fail(f"--column {args.column} is out of range: {run.task.name} conditions have {dC} values")
    offsets = args.offsets
    J = len(offsets)
    shifted = shifted_conditions(training, args.column, offsets)
    # Rows: the local controllers on their shifted starts, then the policy on the same.
    conditions = jnp.asarray(np.concatenate([shifted, shifted]))
    own = np.repeat(np.arange(N), J)
    controllers = jax.tree.map(lambda a: jnp.concatenate([a[own], jnp.zeros_like(a[own])]), run.state.controllers)
    use_policy = jnp.arange(2 * N * J) >= N * J
    noise = jnp.zeros((2 * N * J, 1, run.config.T, run.problem.env.dU))
    samples = jax.device_get(rollout_rows(run.problem, run.state, conditions, controllers, use_policy, noise))
    metrics = experiment.rollout_metrics(run.task, samples)
    valid = np.asarray(samples.valid[:, 0])
    headline = metrics[run.task.headline]

    print(f"{run.task.name} run {args.run_dir} after {int(run.state.iteration)} iterations"
          f"{' (best/)' if args.best else ''}: {run.task.headline} from training conditions shifted in c{args.column}")
    print(f"{'condition':>9s} {'c' + str(args.column):>10s} {'actor':>7s}"
          + "".join(f" {offset:>+9.4g}" for offset in offsets))
    for i in range(N):
        for name, base in (("local", 0), ("policy", N * J)):
            values = headline[base + i * J: base + (i + 1) * J]
            cells = "".join(f" {v:9.4g}" if ok else f" {'diverged':>9s}"
                            for v, ok in zip(values, valid[base + i * J: base + (i + 1) * J]))
            print(f"{i:9d} {training[i, args.column]:10.4g} {name:>7s}{cells}")
    if args.csv:
        rows = []
        for r in range(2 * N * J):
            i, j = divmod(r % (N * J), J)
            rows.append({"condition": i, "actor": "policy" if r >= N * J else "local", "column": args.column,
                         "offset": offsets[j], "value": float(conditions[r, args.column]), "diverged": int(not valid[r]),
                         **{name: float(v[r]) for name, v in metrics.items()}})
        write_new_csv(args.csv, rows)
        print(f"rows: {args.csv}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
