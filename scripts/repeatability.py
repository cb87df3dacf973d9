#!/usr/bin/env python
"""Same seed, same numbers? Two uninterrupted runs and one stopped and resumed, compared.

    python scripts/repeatability.py --output /tmp/rep --iterations 4 --split 2 -- --task finger

Runs ``scripts/train.py FLAGS`` three times into OUTPUT/{a,b,resumed} (the last with
``--iterations SPLIT`` and then ``--resume --iterations N``) and reports whether every
metrics value (wall-clock seconds aside) and every checkpoint leaf of the last iteration
is bit-equal between a and b and between a and resumed, and the median seconds per
iteration after the first (a's). Pass ``--no-deterministic`` among FLAGS to see what XLA's
GPU reductions do without deterministic ops. Exit status 0 when both comparisons are equal;
a train.py run that fails ends it with that run's last line of stderr and its exit status.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from scripts.cli import OneLineParser, directory_problem, positive_int  # noqa: E402

TRAIN = os.path.join(os.path.dirname(os.path.abspath(__file__)), "train.py")
REPORT = "report.json"


class TrainFailed(Exception):
    """A train.py run ended with a non-zero status: the message names its --output and ends
    with its last line of stderr (its one-line error for a bad flag); ``returncode`` is the
    status to pass on."""

    def __init__(self, message: str, returncode: int):
        super().__init__(message)
        self.returncode = returncode


def _train(flags: list[str], output: str) -> None:
    result = subprocess.run([sys.executable, TRAIN, "--no-progress", *flags, "--output", output],
                            capture_output=True, text=True)
    if result.returncode != 0:
        lines = result.stderr.strip().splitlines()
        said = lines[-1].strip() if lines else f"exit status {result.returncode} and no message"
        raise TrainFailed(f"train.py --output {output} failed: {said}", max(result.returncode, 1))


def output_problem(output: str):
    """Why OUTPUT cannot take the three runs and the report, or None: asked before the first
    training, so a bad --output is not found minutes later. A missing OUTPUT is made by
    train.py (parents too); an existing one must be empty."""
    if output.strip() and os.path.isdir(output):
        try:
            if os.listdir(output):
                return f"--output {output} is not empty"
        except OSError as error:
            return f"--output {output} cannot be listed ({error.strerror or error})"
    return directory_problem("--output", output, REPORT)


def _rows(directory: str) -> list[dict]:
    with open(os.path.join(directory, "metrics.jsonl")) as handle:
        return [json.loads(line) for line in handle if line.strip()]


def differing_metrics(a: list[dict], b: list[dict]) -> list[str]:
    """'iteration i: key' for every metrics value that is not bit-equal (seconds aside)."""
    if len(a) != len(b):
        return [f"{len(a)} rows against {len(b)}"]
    out = []
    for i, (row_a, row_b) in enumerate(zip(a, b)):
        for key in sorted(set(row_a) | set(row_b)):
            if key != "seconds" and row_a.get(key) != row_b.get(key):
                out.append(f"iteration {i}: {key}")
    return out


def _last_checkpoint_leaves(directory: str) -> list[np.ndarray]:
    import jax
    import tasks
    from gpsjax.run import experiment

    run = experiment.load_run(directory, tasks.get)
    return [np.asarray(leaf) for leaf in jax.tree.leaves(jax.device_get(run.state))]


def differing_leaves(dir_a: str, dir_b: str) -> int:
    """How many leaves of the two runs' last checkpoints differ (NaN equal to NaN)."""
    leaves_a, leaves_b = _last_checkpoint_leaves(dir_a), _last_checkpoint_leaves(dir_b)
    return sum(not np.array_equal(x, y, equal_nan=True) for x, y in zip(leaves_a, leaves_b)) + abs(
        len(leaves_a) - len(leaves_b))


def main(argv=None) -> int:
    parser = OneLineParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output", required=True)
    parser.add_argument("--iterations", type=positive_int, default=4)
    parser.add_argument("--split", type=positive_int, default=2, help="iterations before the stop (< --iterations)")
    parser.add_argument("flags", nargs="*", help="train.py flags (after --)")
    args = parser.parse_args(argv)
    if args.split >= args.iterations:
        parser.fail("--split must be smaller than --iterations")
    problem = output_problem(args.output)
    if problem:
        parser.fail(problem)
    try:
        return _compare(args)
    except TrainFailed as failure:
        # train.py's own one line (a bad flag among FLAGS, say), not a traceback around it.
        print(f"{parser.prog}: error: {failure}", file=sys.stderr)
        return failure.returncode


def _compare(args) -> int:
    a, b, resumed = (os.path.join(args.output, name) for name in ("a", "b", "resumed"))
    n = str(args.iterations)
    _train([*args.flags, "--iterations", n], a)
    _train([*args.flags, "--iterations", n], b)
    _train([*args.flags, "--iterations", str(args.split)], resumed)
    # The ops choice is a process setting, not part of run.json: the resume must repeat it.
    ops = [flag for flag in args.flags if flag in ("--deterministic", "--no-deterministic")]
    _train(["--resume", *ops, "--iterations", n], resumed)
    rows_a = _rows(a)
    report = {
        "flags": args.flags,
        "rerun_differs": differing_metrics(rows_a, _rows(b)),
        "resume_differs": differing_metrics(rows_a, _rows(resumed)),
        "rerun_checkpoint_leaves_differing": differing_leaves(a, b),
        "resume_checkpoint_leaves_differing": differing_leaves(a, resumed),
        "median_seconds_per_iteration_after_the_first": statistics.median(r["seconds"] for r in rows_a[1:])
        if len(rows_a) > 1 else None,
        "first_iteration_seconds": rows_a[0]["seconds"],
    }
    with open(os.path.join(args.output, REPORT), "w") as handle:
        json.dump(report, handle, indent=1)
    print(json.dumps(report, indent=1))
    equal = not (report["rerun_differs"] or report["resume_differs"] or report["rerun_checkpoint_leaves_differing"]
                 or report["resume_checkpoint_leaves_differing"])
    return 0 if equal else 1


if __name__ == "__main__":
    sys.exit(main())
