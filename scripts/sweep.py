#!/usr/bin/env python
"""Run several training runs side by side on one machine and tabulate first vs last iteration.

    python scripts/sweep.py --output sweeps/zero-start \\
        --run "badmm-s0=--start zero --seed 0" --run "mdgps-s0=--start zero --algorithm mdgps --seed 0"

Each --run NAME=FLAGS starts ``scripts/train.py --no-progress --output OUTPUT/NAME FLAGS``
(task finger unless FLAGS say otherwise) as its own process, all at once (a GPU is shared;
each process gets an equal slice of its memory). When all have ended, OUTPUT/summary.md
holds one row per run: the first and the last iteration's local / seen / unseen headline
metric and unseen cost, the counted failures over the run, wall clock and exit status;
OUTPUT/summary.json the same numbers, and OUTPUT/curves.png the runs' learning curves side
by side (local / seen / unseen headline metric per iteration, one line per run). Runs keep
their own files (metrics.jsonl, plot).

    python scripts/sweep.py --output tables/finger --existing runs/a --existing runs/b

tabulates and plots runs made earlier (each named by its directory) without starting any.
"""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from scripts.cli import OneLineParser, positive_float  # noqa: E402

def parse_run(text: str) -> tuple[str, list[str]]:
    name, sep, flags = text.partition("=")
    name = name.strip()
    if not sep or not name or "/" in name or name.startswith("."):
        raise ValueError(f"--run expects NAME=FLAGS with a plain NAME, got {text!r}")
    return name, shlex.split(flags)


def read_run(directory: str):
    """(task, run record, metrics rows) of a run directory, or None where it has no
    readable record or no metrics row yet."""
    import tasks
    from gpsjax.run import run_files, run_config

    try:
        record = json.load(open(os.path.join(directory, run_files.RUN_RECORD)))
        task = run_config.resolve_task(record["task"], tasks.get)
        rows = run_files.read_metrics(directory)
    except (OSError, ValueError, KeyError, run_config.RunError):
        return None
    return (task, record, rows) if rows else None


def summarise(directory: str, name: str, returncode: int, seconds: float) -> dict:
    """First and last metrics row of one run, reduced to what a results table shows."""
    from gpsjax.run import report, run_files

    row = {"run": name, "returncode": returncode, "wall_seconds": None if seconds is None else round(seconds, 1)}
    loaded = read_run(directory)
    if loaded is None:
        return row
    task, record, rows = loaded
    headline = task.headline
    row.update(task=record["task"], seed=record["seed"], start=record.get("start", "task"),
               algorithm=record["config"]["algorithm"], conditions=record["config"]["conditions"],
               iterations=len(rows), headline=headline)
    for label, r in (("first", rows[0]), ("last", rows[-1])):
        for key, _ in report.CURVES:
            row[f"{label}_{key}"] = r.get(f"{key}_{headline}")
        row[f"{label}_policy_test_cost"] = r.get("policy_test_cost")
    # The problem counters the progress line shows (report.problems), summed over the run.
    failures = {}
    for r in rows:
        for key, count in report.problems(r).items():
            failures[key] = failures.get(key, 0) + count
    row["failures"] = failures
    best = run_files.read_best(directory) if os.path.exists(os.path.join(directory, run_files.BEST_RECORD)) else None
    if best is not None:
        matching = [r for r in rows if r["iteration"] == best["iteration"]]
        if matching:
            row["best_iteration"] = best["iteration"] + 1
            row["best_policy_test"] = matching[0].get(f"policy_test_{headline}")
    row["run_seconds"] = round(sum(r["seconds"] for r in rows), 1)
    return row


def table(rows: list[dict]) -> str:
    def fmt(value):
        return "-" if value is None else f"{value:.3g}" if isinstance(value, float) else str(value)

    head = ("run", "algorithm", "start", "N", "seed", "iters", "local 1st->last", "seen 1st->last",
            "unseen 1st->last", "unseen cost 1st->last", "best val it (unseen)", "failures", "s", "rc")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        pair = lambda k: f"{fmt(r.get('first_' + k))} -> {fmt(r.get('last_' + k))}"
        failures = ", ".join(f"{k} {v}" for k, v in r.get("failures", {}).items() if v) or "none"
        best = f"{r['best_iteration']} ({fmt(r['best_policy_test'])})" if "best_iteration" in r else "-"
        lines.append("| " + " | ".join([r["run"], fmt(r.get("algorithm")), fmt(r.get("start")), fmt(r.get("conditions")),
                                        fmt(r.get("seed")), fmt(r.get("iterations")), pair("local"),
                                        pair("policy_train"), pair("policy_test"), pair("policy_test_cost"), best,
                                        failures, fmt(r.get("run_seconds")), str(r["returncode"])]) + " |")
    return "\n".join(lines)


def curves_figure(directories: dict[str, str]):
    """One panel per table column (local, seen, unseen), one line per run: the headline
    metric per iteration, log scale (the finger's errors span 20 deg to 0.05)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from gpsjax.run import report

    figure, axes = plt.subplots(1, len(report.CURVES), figsize=(15, 4.2), sharey=True)
    runs = {name: loaded for name, directory in directories.items() if (loaded := read_run(directory)) is not None}
    for axis, (key, label) in zip(axes, report.CURVES):
        for name, (task, _, rows) in runs.items():
            axis.plot([r["iteration"] + 1 for r in rows], [r[f"{key}_{task.headline}"] for r in rows], label=name)
        axis.set_title(label)
        axis.set_xlabel("iteration")
        axis.set_yscale("log")
        axis.grid(alpha=0.3, which="both")
    axes[0].set_ylabel(" / ".join(sorted({task.headline for task, _, _ in runs.values()})))
    if runs:  # a sweep whose runs all failed before their first iteration has no lines
        axes[-1].legend(fontsize=7)
    figure.tight_layout()
    return figure


def write_summary(output: str, rows: list[dict], directories: dict[str, str]) -> str:
    """summary.json, summary.md and curves.png in ``output``; returns the table's text."""
    with open(os.path.join(output, "summary.json"), "w") as handle:
        json.dump(rows, handle, indent=1)
    text = table(rows)
    with open(os.path.join(output, "summary.md"), "w") as handle:
        handle.write(text + "\n")
    figure = curves_figure(directories)
    figure.savefig(os.path.join(output, "curves.png"), dpi=110)
    return text


def _last_error(log_path: str) -> str:
    """': <the log's last line>' where a failed run's log ends in an error (train.py's
    one-line "error: ..." or a traceback's last line, "SomeError: ..."), so its reason is
    on the console and not only in its log; else ''."""
    import re

    try:
        lines = [line.strip() for line in open(log_path, errors="replace") if line.strip()]
    except OSError:
        return ""
    last = lines[-1] if len(lines) > 1 else ""  # the first line is the command itself
    return f": {last}" if re.search(r"(^|\s)error: |^\w*(Error|Exception)\b", last) else ""


def main(argv=None) -> int:
    parser = OneLineParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output", required=True, help="directory for the runs and the summary")
    parser.add_argument("--run", action="append", default=[], metavar="NAME=FLAGS", help="repeatable")
    parser.add_argument("--existing", action="append", default=[], metavar="RUN_DIR",
                        help="tabulate and plot a run made earlier (repeatable; instead of --run)")
    parser.add_argument("--timeout", type=positive_float, default=None,
                        help="seconds before every run still going is stopped")
    args = parser.parse_args(argv)
    if not args.output.strip():
        parser.fail("--output is empty")
    if os.path.exists(args.output) and not os.path.isdir(args.output):
        parser.fail(f"--output {args.output} exists and is not a directory")
    # A sweep writes summary.*, curves.png and (with --run) its runs' logs: an earlier
    # sweep's are never overwritten.
    if os.path.exists(os.path.join(args.output, "summary.md")):
        parser.fail(f"{args.output} already holds a summary; choose another --output")
    if args.existing:
        from gpsjax.run import run_files

        if args.run:
            parser.fail("give either --run or --existing, not both")
        directories = {os.path.basename(os.path.normpath(d)): d for d in args.existing}
        if len(directories) != len(args.existing):
            parser.fail("--existing run directories must have distinct names")
        missing = [d for d in args.existing if not os.path.isfile(os.path.join(d, run_files.METRICS))]
        if missing:
            parser.fail(f"{missing[0]} is not a run directory (no metrics.jsonl)")
        unreadable = [d for d in args.existing if read_run(d) is None]
        if unreadable:
            parser.fail(f"{unreadable[0]} has no readable run record or no iteration in its metrics.jsonl yet")
        os.makedirs(args.output, exist_ok=True)
        # The exit status of an earlier run is not known here: "-" in the table.
        rows = [summarise(d, name, "-", None) for name, d in directories.items()]
        print(write_summary(args.output, rows, directories))
        return 0
    try:
        runs = [parse_run(text) for text in args.run]
    except ValueError as error:
        parser.fail(str(error))
    if not runs:
        parser.fail("give at least one --run NAME=FLAGS (or --existing RUN_DIR to tabulate runs made earlier)")
    names = [name for name, _ in runs]
    if len(set(names)) != len(names):
        parser.fail("run names must be distinct")
    # A run given --resume continues its own directory and appends to its log (a sweep
    # stopped by --timeout resumes in place); any other run there would replace them.
    resumed = {name for name, flags in runs if "--resume" in flags}
    taken = [name for name in names if name not in resumed and (
        os.path.exists(os.path.join(args.output, f"{name}.log")) or os.path.exists(os.path.join(args.output, name)))]
    if taken:
        parser.fail(f"{os.path.join(args.output, taken[0])} already exists (an earlier sweep's run or log); "
                    f"choose another --output or run name")
    os.makedirs(args.output, exist_ok=True)
    env = dict(os.environ)
    # Without this every JAX process would reserve 75% of the GPU's memory at start.
    env.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", f"{min(0.9 / len(runs), 0.75):.3f}")
    train = os.path.join(os.path.dirname(os.path.abspath(__file__)), "train.py")
    processes = {}
    for name, flags in runs:
        if "--task" not in flags:
            flags = ["--task", "finger", *flags]
        log = open(os.path.join(args.output, f"{name}.log"), "a" if name in resumed else "w")
        command = [sys.executable, train, "--no-progress", "--output", os.path.join(args.output, name), *flags]
        log.write(" ".join(shlex.quote(c) for c in command) + "\n")
        log.flush()
        processes[name] = (subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=env), time.time(), log)
    print(f"{len(runs)} runs started; logs in {args.output}/<name>.log", flush=True)
    deadline = None if args.timeout is None else time.time() + args.timeout
    ended = {}
    while len(ended) < len(processes):
        for name, (process, began, log) in processes.items():
            if name in ended:
                continue
            if deadline is not None and time.time() > deadline and process.poll() is None:
                process.terminate()
            if process.poll() is not None:
                ended[name] = (process.returncode, time.time() - began)
                log.close()
                reason = _last_error(log.name) if process.returncode else ""
                print(f"{name}: exit {process.returncode} after {ended[name][1]:.0f} s{reason}", flush=True)
        time.sleep(1.0)
    rows = [summarise(os.path.join(args.output, name), name, *ended[name]) for name in names]
    print(write_summary(args.output, rows, {name: os.path.join(args.output, name) for name in names}))
    return 0 if all(r["returncode"] == 0 for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
