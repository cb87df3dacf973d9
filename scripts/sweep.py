#!/usr/bin/env python
"""Run several training runs side by side on one machine and tabulate first vs last iteration.

    python scripts/sweep.py --output sweeps/zero-start \\
        --run "badmm-s0=--start zero --seed 0" --run "mdgps-s0=--start zero --algorithm mdgps --seed 0"

Each --run NAME=FLAGS starts ``scripts/train.py --no-progress --output OUTPUT/NAME FLAGS``
(task finger unless FLAGS say otherwise) as its own process (a GPU is shared; each process
gets an equal slice of its memory). Runs whose FLAGS differ only in --seed compile the same
programs: the first of each such group starts at once, the others when it has finished
its first iteration (or ended), and read its programs from the compile cache instead of
compiling them again beside it (docs/performance.md, "Start-up and per-iteration
overhead", has what that saves); ``--no-stagger`` starts every run at once. When all
have ended, OUTPUT/summary.md holds one row per run: the first and the last iteration's local / seen / unseen headline
metric and unseen cost, the counted failures over the run, wall clock and exit status;
OUTPUT/summary.json the same numbers, and OUTPUT/curves.png the runs' learning curves side
by side (local / seen / unseen headline metric per iteration, one line per run). Runs keep
their own files (metrics.jsonl, plot).

A sweep stopped by --timeout (or any sweep) continues in place: the same --output with
each run to go on given --resume (``--run "badmm-s0=--start zero --seed 0 --resume"``),
and a run that holds no run yet (stopped before its first iteration, or not started
because the timeout came first) given as it was; the sweep prints that command.
The new summary holds every run of the sweep (those not given again keep their rows); the
earlier one is kept as summary.1.md, summary.1.json and curves.1.png (then .2, ...).

    python scripts/sweep.py --output tables/finger --existing runs/a --existing runs/b

tabulates and plots runs made earlier (each named by its directory) without starting any;
a run whose files are damaged is refused, naming the file.

``--evaluate N`` (with ``--evaluate-seed S``, default 1) then evaluates every run that
ended well (with --existing: every run given), its latest checkpoint and its best/, on
the same N fresh unseen conditions (``scripts/evaluate.py RUN --conditions N --seed S
--json ...``, up to six at once, those of one setting after its first, as the runs;
under the same --timeout as the runs): one fixed set for
every run and setting, as docs/results.md's 1,000-condition tables. Each table goes to
OUTPUT/NAME-{last,best}<iteration>-fixed<N>s<S>.json with its console output beside it
(.log); a sweep continued in place evaluates only what is new, and a file there that is
not this run's evaluation is named and left alone. The summary gains a column: the
headline metric's mean and median on the fixed set (and the success rate, where the task
has one), last iteration and best/.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import subprocess
import sys
import time
from typing import Optional

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from scripts.cli import OneLineParser, directory_problem, non_negative_int, positive_float, positive_int  # noqa: E402

SUMMARY_FILES = ("summary.md", "summary.json", "curves.png")
NOT_STARTED = "not started"  # the exit-status cell of a run the --timeout came before  # summary.md last written: "there is a summary"


def parse_run(text: str) -> tuple[str, list[str]]:
    name, sep, flags = text.partition("=")
    name = name.strip()
    if not sep or not name or "/" in name or name.startswith("."):
        raise ValueError(f"--run expects NAME=FLAGS with a plain NAME, got {text!r}")
    # OUTPUT/NAME and OUTPUT/NAME.log must not be the sweep's own files or another run's log.
    if name.endswith(".log") or re.fullmatch(r"(summary|curves)(\.\d+)?\.(md|json|png)", name):
        raise ValueError(f"--run name {name!r} would clash with the sweep's own files; choose another NAME")
    return name, shlex.split(flags)


def gives_flag(flags: list[str], flag: str, shortest: str) -> bool:
    """Whether train.py would read one of ``flags`` as ``flag``: itself, ``flag=VALUE``, or an
    abbreviation argparse accepts (a prefix at least as long as ``shortest``)."""
    names = (token.split("=", 1)[0] for token in flags if token.startswith("--"))
    return any(len(name) >= len(shortest) and flag.startswith(name) for name in names)


class UnreadableRun(Exception):
    """What keeps a run directory out of the table, in words that name the file."""


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _counts(row: dict) -> bool:
    """Whether report.problems can count ``row``'s problem counters (all numbers)."""
    from gpsjax.run import report

    try:
        report.problems(row)
    except (TypeError, ValueError):
        return False
    return True


def read_run(directory: str):
    """(task, run record as run_files.read_run_record gives it, metrics rows, best.json's
    record or None) of a run directory, with every value the table and the curves use
    checked, so that a damaged run is found before any summary file is written.
    UnreadableRun where it has no readable record, no iteration yet, or a damaged file."""
    import tasks
    from gpsjax.run import checkpoint, report, run_config, run_files

    record_path = os.path.join(directory, run_files.RUN_RECORD)
    metrics_path = os.path.join(directory, run_files.METRICS)
    try:
        # The reader every load of a run uses: what it refuses, train.py would not resume.
        record = run_files.read_run_record(record_path)
        task = run_config.resolve_task(record["task"], tasks.get, record_path)
        rows = run_files.read_metrics(directory)
        best = run_files.read_best(directory)
    except (OSError, checkpoint.CheckpointError, run_config.RunError) as error:
        raise UnreadableRun(str(error)) from None
    if not rows:
        raise UnreadableRun(f"{metrics_path} holds no iteration yet")
    needed = ["seconds", *(f"{key}_{task.headline}" for key, _ in report.CURVES)]
    for row in rows:
        where = f"{metrics_path}: iteration {row['iteration'] + 1}"
        missing = [key for key in needed if row.get(key) is None]
        if missing:
            raise UnreadableRun(f"{where} has no {missing[0]}")
        wrong = [key for key in (*needed, "policy_test_cost") if row.get(key) is not None and not _is_number(row[key])]
        if wrong:
            raise UnreadableRun(f"{where}'s {wrong[0]} is not a number: {row[wrong[0]]!r}"[:300])
        if not _counts(row):
            bad = next(key for key in row if not _counts({key: row[key]}))
            raise UnreadableRun(f"{where}'s problem counter {bad} is not a number: {row[bad]!r}"[:300])
    return task, record, rows, best


def summarise(directory: str, name: str, returncode, seconds: Optional[float]) -> dict:
    """First and last metrics row of one run, reduced to what a results table shows; only
    name, exit status and wall clock where the run cannot be read (see read_run)."""
    from gpsjax.run import report

    row = {"run": name, "returncode": returncode, "wall_seconds": round(seconds, 1) if _is_number(seconds) else None}
    try:
        task, record, rows, best = read_run(directory)
    except UnreadableRun:
        return row
    headline = task.headline
    row.update(task=record["task"], seed=record["seed"], start=record["start"],
               algorithm=record["config"].algorithm, conditions=record["config"].conditions,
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
    if best is not None:
        matching = [r for r in rows if r["iteration"] == best["iteration"]]
        if matching:
            row["best_iteration"] = best["iteration"] + 1
            row["best_policy_test"] = matching[0].get(f"policy_test_{headline}")
    row["run_seconds"] = round(sum(r["seconds"] for r in rows), 1)
    return row


FIXED_SET_PARALLEL = 6  # evaluations at once: what one GPU takes beside each other (docs/performance.md)


def fixed_set_file(output: str, name: str, which: str, iteration: int, conditions: int, seed: int) -> str:
    """Where the evaluation of run ``name``'s ``which`` ("last" or "best") policy, from
    ``iteration`` (counted from 1), on the fixed set (``conditions`` fresh of ``seed``) is
    kept; its console output goes beside it, with .log for .json."""
    return os.path.join(output, f"{name}-{which}{iteration}-fixed{conditions}s{seed}.json")


def fixed_set_targets(output: str, directories: dict[str, str], conditions: int, seed: int) -> list:
    """(name, run directory, which, iteration, its JSON path) of each evaluation a summary
    of ``directories`` needs on the fixed set: each readable run's latest checkpoint (what
    evaluate.py loads) and its best/ where best.json names one."""
    from gpsjax.run import checkpoint, run_files

    targets = []
    for name, (_, _, _, best) in _readable_runs(directories).items():
        directory = directories[name]
        last = checkpoint.latest_step(os.path.join(directory, run_files.CHECKPOINTS))
        for which, iteration in (("last", last), ("best", None if best is None else best["iteration"] + 1)):
            if iteration:
                targets.append((name, directory, which, iteration,
                                fixed_set_file(output, name, which, iteration, conditions, seed)))
    return targets


def read_fixed_set(path: str, directory: str, which: str, iteration: int, conditions: int, seed: int) -> dict:
    """The evaluate.py table in ``path`` if it is this run's ``which`` policy from
    ``iteration`` on this fixed set; ValueError saying why not (unreadable, another run's)."""
    try:
        table = json.load(open(path))
        said = (table["run"], table["best"], table["iteration"], table["unseen_conditions"], table["unseen_seed"])
        unseen, headline = table["rows"]["policy_test"], table["headline"]
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise ValueError(f"{path} is unreadable ({error})") from None
    wanted = (os.path.abspath(directory), which == "best", iteration, conditions, seed)
    if said != wanted:
        raise ValueError(f"{path} is another evaluation (run, best, iteration, conditions, seed: {said}, "
                         f"not {wanted})")
    return {"iteration": iteration, "mean": unseen.get(headline), "median": unseen.get(f"median_{headline}"),
            "success": unseen.get("success")}


def evaluate_fixed_set(output: str, targets: list, conditions: int, seed: int, env: dict,
                       deadline: Optional[float] = None, stagger: bool = True) -> bool:
    """Runs scripts/evaluate.py on every target (``fixed_set_targets``) with no file yet,
    at most FIXED_SET_PARALLEL at once (a GPU is shared, as by the runs), each stopped at
    ``deadline`` (time.time()) if one is given; says how each ended. With ``stagger`` (and
    the compile cache on), the evaluations of runs whose records differ only in their seed
    (the same programs; a run's last and best/ too) wait for the first of them to end and
    read its programs from the compile cache. A file already there is never overwritten:
    reused if it is this evaluation, else named as not reused. True when every evaluation
    the summary needs is there and this run's."""
    evaluate = os.path.join(os.path.dirname(os.path.abspath(__file__)), "evaluate.py")
    todo, complete = [], True
    for name, directory, which, iteration, path in targets:
        if not os.path.exists(path):
            todo.append((name, directory, which, path))
            continue
        try:
            read_fixed_set(path, directory, which, iteration, conditions, seed)
        except ValueError as error:
            print(f"{name}: not reused: {error}", flush=True)
            complete = False
    if not todo:
        return complete
    if deadline is not None and time.time() > deadline:
        print(f"--timeout reached: {len(todo)} fixed-set evaluations not run", flush=True)
        return False
    parallel = min(FIXED_SET_PARALLEL, len(todo))
    env = dict(env)
    env.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", f"{min(0.9 / parallel, 0.75):.3f}")
    print(f"evaluating {len(todo)} policies on {conditions} fixed unseen conditions (seed {seed}), {parallel} at "
          f"once; logs beside their tables in {output}", flush=True)
    stagger = stagger and env.get("GPSJAX_COMPILE_CACHE") != ""
    program = {path: _program_key(directory) if stagger else path for _, directory, _, path in todo}
    waiting, running, compiled = list(todo), [], set()
    while waiting or running:
        for target in list(waiting):
            if len(running) >= parallel:
                break
            name, directory, which, path = target
            key = program[path]
            if key not in compiled and any(program[entry[4]] == key for entry in running):
                continue  # its programs are being compiled by another evaluation: read them after
            waiting.remove(target)
            log = open(os.path.splitext(path)[0] + ".log", "a")
            command = [sys.executable, evaluate, directory, "--conditions", str(conditions), "--seed", str(seed),
                       "--json", path, *(["--best"] if which == "best" else [])]
            log.write(" ".join(shlex.quote(c) for c in command) + "\n")
            log.flush()
            running.append((name, which, subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=env), log,
                            path))
        for entry in list(running):
            name, which, process, log, path = entry
            if deadline is not None and time.time() > deadline and process.poll() is None:
                process.terminate()
            if process.poll() is not None:
                running.remove(entry)
                compiled.add(program[path])
                log.close()
                if process.returncode:
                    complete = False
                    print(f"{name}: the {which} policy's evaluation ended with exit {process.returncode}"
                          f"{_last_error(log.name)}", flush=True)
        time.sleep(0.5)
    return complete


def _program_key(directory: str) -> str:
    """Runs whose run.json are equal but for the seed evaluate with the same programs."""
    from gpsjax.run import run_files

    try:
        record = json.load(open(os.path.join(directory, run_files.RUN_RECORD)))
    except (OSError, ValueError):
        return directory
    if not isinstance(record, dict):
        return directory
    return json.dumps({key: value for key, value in record.items() if key != "seed"}, sort_keys=True, default=str)


def fixed_set_summary(targets: list, name: str, conditions: int, seed: int) -> dict:
    """{"last": ..., "best": ...} of run ``name`` among ``targets`` (``fixed_set_targets``):
    for each evaluation kept that is this run's (``read_fixed_set``), its iteration and the
    unseen row's headline mean, median and success rate (None where the task has none)."""
    found = {}
    for _, directory, which, iteration, path in (t for t in targets if t[0] == name):
        try:
            found[which] = read_fixed_set(path, directory, which, iteration, conditions, seed)
        except ValueError:
            continue
    return found


def with_fixed_set(args, row: dict, targets: list) -> dict:
    """``row`` with its fixed-set evaluations (``fixed_set_summary`` of ``targets``) where
    --evaluate was given."""
    if args.evaluate:
        row["fixed"] = {"conditions": args.evaluate, "seed": args.evaluate_seed,
                        **fixed_set_summary(targets, row["run"], args.evaluate, args.evaluate_seed)}
    return row


def table(rows: list[dict]) -> str:
    def fmt(value):
        return "-" if value is None else f"{value:.3g}" if isinstance(value, float) else str(value)

    head = ("run", "algorithm", "start", "N", "seed", "iters", "local 1st->last", "seen 1st->last",
            "unseen 1st->last", "unseen cost 1st->last", "best val it (unseen)", "failures", "s", "rc")
    fixed = next((r["fixed"] for r in rows if r.get("fixed")), None)
    if fixed:
        head += (f"fixed {fixed['conditions']} (seed {fixed['seed']}): last; best/ (mean, median, success)",)

    def fixed_cell(r) -> str:
        def one(found):
            success = "" if found["success"] is None else f", {100 * found['success']:.1f} %"
            return f"{fmt(found['mean'])}, {fmt(found['median'])}{success} (it {found['iteration']})"

        found = r.get("fixed") or {}
        return "; ".join(one(found[w]) if w in found else "-" for w in ("last", "best"))

    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        pair = lambda k: f"{fmt(r.get('first_' + k))} -> {fmt(r.get('last_' + k))}"
        failures = ", ".join(f"{k} {v}" for k, v in r.get("failures", {}).items() if v) or "none"
        best = f"{r['best_iteration']} ({fmt(r['best_policy_test'])})" if "best_iteration" in r else "-"
        lines.append("| " + " | ".join([r["run"], fmt(r.get("algorithm")), fmt(r.get("start")), fmt(r.get("conditions")),
                                        fmt(r.get("seed")), fmt(r.get("iterations")), pair("local"),
                                        pair("policy_train"), pair("policy_test"), pair("policy_test_cost"), best,
                                        failures, fmt(r.get("run_seconds")), str(r["returncode"])]
                                       + ([fixed_cell(r)] if fixed else [])) + " |")
    return "\n".join(lines)


def _readable_runs(directories: dict[str, str]) -> dict:
    runs = {}
    for name, directory in directories.items():
        try:
            runs[name] = read_run(directory)
        except UnreadableRun:
            pass
    return runs


def curves_figure(directories: dict[str, str]):
    """One panel per table column (local, seen, unseen), one line per run: the headline
    metric per iteration, log scale (the finger's errors span 20 deg to 0.05)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from gpsjax.run import report

    figure, axes = plt.subplots(1, len(report.CURVES), figsize=(15, 4.2), sharey=True)
    runs = _readable_runs(directories)
    for axis, (key, label) in zip(axes, report.CURVES):
        for name, (task, _, rows, _) in runs.items():
            axis.plot([r["iteration"] + 1 for r in rows], [r[f"{key}_{task.headline}"] for r in rows], label=name)
        axis.set_title(label)
        axis.set_xlabel("iteration")
        axis.set_yscale("log")
        axis.grid(alpha=0.3, which="both")
    axes[0].set_ylabel(" / ".join(sorted({task.headline for task, _, _, _ in runs.values()})))
    if runs:  # a sweep whose runs all failed before their first iteration has no lines
        axes[-1].legend(fontsize=7)
    figure.tight_layout()
    return figure


def _numbered(file_name: str, number: int) -> str:
    root, extension = os.path.splitext(file_name)
    return f"{root}.{number}{extension}"


def set_aside_summary(output: str) -> None:
    """Renames an earlier summary in ``output`` (a sweep continued in place) to
    summary.N.md, summary.N.json and curves.N.png, N the first number free: kept, not
    overwritten."""
    number = 1
    while any(os.path.exists(os.path.join(output, _numbered(f, number))) for f in SUMMARY_FILES):
        number += 1
    for file_name in SUMMARY_FILES:
        if os.path.exists(os.path.join(output, file_name)):
            os.rename(os.path.join(output, file_name), os.path.join(output, _numbered(file_name, number)))


def write_summary(output: str, rows: list[dict], directories: dict[str, str]) -> str:
    """summary.json, summary.md and curves.png in ``output``; returns the table's text.
    Everything is made before anything is written, and summary.md (which makes a later
    sweep refuse the folder) comes last, so a failure leaves no summary blocking a rerun."""
    text = table(rows)
    figure = curves_figure(directories)
    set_aside_summary(output)
    figure.savefig(os.path.join(output, "curves.png"), dpi=110)
    with open(os.path.join(output, "summary.json"), "w") as handle:
        json.dump(rows, handle, indent=1)
    with open(os.path.join(output, "summary.md"), "w") as handle:
        handle.write(text + "\n")
    return text


def _last_error(log_path: str) -> str:
    """': <the log's last line>' where a failed run's log ends in an error (train.py's
    one-line "error: ..." or a traceback's last line, "SomeError: ..."), so its reason is
    on the console and not only in its log; else ''."""
    try:
        lines = [line.strip() for line in open(log_path, errors="replace") if line.strip()]
    except OSError:
        return ""
    last = lines[-1] if len(lines) > 1 else ""  # the first line is the command itself
    return f": {last}" if re.search(r"(^|\s)error: |^\w*(Error|Exception)\b", last) else ""


def make_output(parser, output: str) -> None:
    """Makes ``output`` for the runs and the summary, or fails in one line (a file on the
    way, no permission, a read-only disk): asked before any run starts, so hours of
    training do not end in a traceback."""
    problem = directory_problem("--output", output, "summary.md")
    if problem:
        parser.fail(problem)
    try:
        os.makedirs(output, exist_ok=True)
    except OSError as error:
        parser.fail(f"--output {output} cannot be made ({error.strerror or error})")


def earlier_rows(output: str) -> list[dict]:
    """The rows of the summary.json a sweep in ``output`` wrote; ValueError if unreadable."""
    try:
        rows = json.load(open(os.path.join(output, "summary.json")))
    except (OSError, ValueError) as error:
        raise ValueError(f"{os.path.join(output, 'summary.json')} is unreadable ({error})") from None
    if not isinstance(rows, list) or not all(isinstance(r, dict) and isinstance(r.get("run"), str) for r in rows):
        raise ValueError(f"{os.path.join(output, 'summary.json')} holds no list of runs")
    return rows


def main(argv=None) -> int:
    parser = OneLineParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output", required=True, help="directory for the runs and the summary")
    parser.add_argument("--run", action="append", default=[], metavar="NAME=FLAGS",
                        help="repeatable; FLAGS with --resume continue OUTPUT/NAME in place")
    parser.add_argument("--existing", action="append", default=[], metavar="RUN_DIR",
                        help="tabulate and plot a run made earlier (repeatable; instead of --run)")
    parser.add_argument("--timeout", type=positive_float, default=None,
                        help="seconds before every run still going is stopped (the sweep then prints the command "
                             "that continues it)")
    parser.add_argument("--stagger", action=argparse.BooleanOptionalAction, default=True,
                        help="runs whose flags differ only in --seed share their compiled programs: start one "
                             "of each such group first and the others once it has finished its first iteration "
                             "(or ended), so that they read its programs from the compile cache instead of "
                             "compiling them again at the same time (default; --no-stagger starts all at once)")
    parser.add_argument("--evaluate", type=positive_int, default=None, metavar="N",
                        help="then evaluate every run that ended well (with --existing: every run given), its "
                             "last iteration and best/, on the same N fresh unseen conditions: a column of the "
                             "summary; exit 1 if an evaluation fails")
    parser.add_argument("--evaluate-seed", type=non_negative_int, default=1, metavar="S",
                        help="seed of --evaluate's conditions (default 1, as evaluate.py's)")
    args = parser.parse_args(argv)
    if not args.output.strip():
        parser.fail("--output is empty")
    if os.path.exists(args.output) and not os.path.isdir(args.output):
        parser.fail(f"--output {args.output} exists and is not a directory")
    # A sweep writes summary.*, curves.png and (with --run) its runs' logs: an earlier
    # sweep's are never overwritten.
    has_summary = os.path.exists(os.path.join(args.output, "summary.md"))
    if args.existing:
        from gpsjax.run import run_files

        if args.run:
            parser.fail("give either --run or --existing, not both")
        if args.timeout is not None:
            parser.fail("--timeout stops runs that --run starts; --existing starts none")
        if has_summary:
            parser.fail(f"{args.output} already holds a summary; choose another --output")
        directories = {os.path.basename(os.path.normpath(d)): d for d in args.existing}
        if len(directories) != len(args.existing):
            parser.fail("--existing run directories must have distinct names")
        missing = [d for d in args.existing if not os.path.isfile(os.path.join(d, run_files.METRICS))]
        if missing:
            parser.fail(f"{missing[0]} is not a run directory (no metrics.jsonl)")
        # A damaged run is refused before anything is written: a table missing a run the
        # command named would pass for the whole comparison.
        for directory in args.existing:
            try:
                read_run(directory)
            except UnreadableRun as error:
                parser.fail(f"--existing {directory} cannot be tabulated: {error}")
        make_output(parser, args.output)
        # Each run's files are read once for the evaluations and the summary's column.
        targets = fixed_set_targets(args.output, directories, args.evaluate, args.evaluate_seed) \
            if args.evaluate else []
        evaluated = not args.evaluate or evaluate_fixed_set(args.output, targets, args.evaluate,
                                                            args.evaluate_seed, dict(os.environ),
                                                            stagger=args.stagger)
        # The exit status of an earlier run is not known here: "-" in the table.
        rows = [with_fixed_set(args, summarise(d, name, "-", None), targets) for name, d in directories.items()]
        print(write_summary(args.output, rows, directories))
        return 0 if evaluated else 1
    try:
        runs = [parse_run(text) for text in args.run]
    except ValueError as error:
        parser.fail(str(error))
    if not runs:
        parser.fail("give at least one --run NAME=FLAGS (or --existing RUN_DIR to tabulate runs made earlier)")
    names = [name for name, _ in runs]
    if len(set(names)) != len(names):
        parser.fail("run names must be distinct")
    for name, flags in runs:
        if gives_flag(flags, "--output", "--ou"):
            parser.fail(f"--run {name}: the sweep sets train.py's --output (to {os.path.join(args.output, name)}); "
                        f"drop it from FLAGS")
    # A run given --resume continues its own directory and appends to its log; any other
    # run there would replace them. A sweep with a summary (one stopped by --timeout, or
    # one to extend) continues in place when every run given resumes one of its runs; the
    # others keep their rows, and the earlier summary is set aside (set_aside_summary).
    resumed = {name for name, flags in runs if gives_flag(flags, "--resume", "--r")}
    earlier = []
    # A run of the earlier sweep that never wrote a run (stopped before its first
    # iteration, or never started) has nothing to resume or to lose: it starts again.
    restarted = set()
    if has_summary:
        strangers = [name for name in names if not os.path.exists(os.path.join(args.output, f"{name}.log"))]
        if strangers:
            parser.fail(f"{args.output} already holds a summary and {strangers[0]} is not one of its runs "
                        f"(no {strangers[0]}.log); choose another --output")
        restarted = {name for name in names if name not in resumed and not _holds_run(args.output, name)}
        if len(resumed) + len(restarted) < len(names):
            parser.fail(f"{args.output} already holds a summary; choose another --output, or give every --run "
                        f"that holds a run --resume to continue that sweep's runs in place")
        try:
            earlier = earlier_rows(args.output)
        except ValueError as error:
            parser.fail(f"{args.output} holds a summary that cannot be continued: {error}; choose another --output")
    taken = [name for name in names if name not in resumed and name not in restarted and (
        os.path.exists(os.path.join(args.output, f"{name}.log")) or os.path.exists(os.path.join(args.output, name)))]
    if taken:
        parser.fail(f"{os.path.join(args.output, taken[0])} already exists (an earlier sweep's run or log); "
                    f"choose another --output or run name")
    make_output(parser, args.output)
    env = dict(os.environ)
    # Without this every JAX process would reserve 75% of the GPU's memory at start.
    env.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", f"{min(0.9 / len(runs), 0.75):.3f}")
    train = os.path.join(os.path.dirname(os.path.abspath(__file__)), "train.py")
    leaders = program_leaders(runs) if args.stagger else {}
    logs = {name: os.path.join(args.output, f"{name}.log") for name in names}
    rows_at_start = {name: _metrics_rows(os.path.join(args.output, name)) for name in names}
    processes = {}

    def command_in_log(name, flags):
        """train.py's command line for a run, written to the head of its log (opened)."""
        if "--task" not in flags:
            flags = ["--task", "finger", *flags]
        log = open(logs[name], "a" if name in resumed or name in restarted else "w")
        command = [sys.executable, train, "--no-progress", "--output", os.path.join(args.output, name), *flags]
        log.write(" ".join(shlex.quote(c) for c in command) + "\n")
        log.flush()
        return command, log

    def start(name, flags):
        command, log = command_in_log(name, flags)
        processes[name] = (subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=env), time.time(), log)

    waiting = [(name, flags) for name, flags in runs if name in leaders]
    for name, flags in runs:
        if name not in leaders:
            start(name, flags)
    print(f"{len(runs)} runs started; logs in {args.output}/<name>.log" if not waiting else
          f"{len(processes)} runs started, {len(waiting)} waiting for the first iteration of the run that compiles "
          f"their programs ({', '.join(sorted(set(leaders.values())))}); logs in {args.output}/<name>.log", flush=True)
    deadline = None if args.timeout is None else time.time() + args.timeout
    ended, stopped = {}, set()
    while len(ended) < len(runs):
        for name, flags in list(waiting):
            leader = leaders[name]
            if deadline is not None and time.time() > deadline:
                waiting.remove((name, flags))
                _, log = command_in_log(name, flags)
                with log:
                    log.write(f"not started: the --timeout came before {leader}'s first iteration\n")
                ended[name] = (NOT_STARTED, None)
                stopped.add(name)
                print(f"{name}: not started (the --timeout came before {leader}'s first iteration)", flush=True)
            elif leader in ended or _metrics_rows(os.path.join(args.output, leader)) > rows_at_start[leader]:
                waiting.remove((name, flags))
                start(name, flags)
        for name, (process, began, log) in processes.items():
            if name in ended:
                continue
            if deadline is not None and time.time() > deadline and process.poll() is None:
                process.terminate()
                stopped.add(name)
            if process.poll() is not None:
                ended[name] = (process.returncode, time.time() - began)
                log.close()
                reason = _last_error(log.name) if process.returncode else ""
                print(f"{name}: exit {process.returncode} after {ended[name][1]:.0f} s{reason}", flush=True)
        time.sleep(1.0)
    # The earlier sweep's order, its runs not given again with their own exit status and wall clock.
    ending = {r["run"]: (r.get("returncode"), r.get("wall_seconds")) for r in earlier}
    ending.update(ended)
    order = list(dict.fromkeys([r["run"] for r in earlier] + names))
    evaluated, targets = True, []
    if args.evaluate:  # under the same --timeout as the runs, so the summary is always written
        targets = fixed_set_targets(args.output, {name: os.path.join(args.output, name) for name in order},
                                    args.evaluate, args.evaluate_seed)
        well = [target for target in targets if ending[target[0]][0] == 0]
        evaluated = evaluate_fixed_set(args.output, well, args.evaluate, args.evaluate_seed, env, deadline,
                                       args.stagger)
    rows = [with_fixed_set(args, summarise(os.path.join(args.output, name), name, *ending[name]), targets)
            for name in order]
    for name in names:
        directory = os.path.join(args.output, name)
        if ended[name][0] == 0 or os.path.exists(os.path.join(directory, "run.json")):
            try:
                read_run(directory)
            except UnreadableRun as error:
                print(f"{name}: only its exit status is in the table: {error}", flush=True)
    directories = {row["run"]: os.path.join(args.output, row["run"]) for row in rows}
    print(write_summary(args.output, rows, directories))
    stopped = [name for name in names if name in stopped and ended[name][0] != 0]
    if stopped:
        # train.py refuses to resume a directory that holds no run (one stopped before its
        # first iteration leaves none): such a run is given again as it was.
        resuming = {name: flags if name in resumed or not _holds_run(args.output, name) else [*flags, "--resume"]
                    for name, flags in runs}
        again = " ".join(f"--run {shlex.quote(name + '=' + shlex.join(resuming[name]))}" for name in stopped)
        print(f"stopped by --timeout: {', '.join(stopped)}; continue in place with: "
              f"python scripts/sweep.py --output {shlex.quote(args.output)} {again}", flush=True)
    return 0 if evaluated and all(returncode == 0 for returncode, _ in ended.values()) else 1


def program_leaders(runs: list[tuple[str, list[str]]]) -> dict[str, str]:
    """{name: the run whose programs it waits for} for every run but the first of its
    group: runs whose flags are equal once --seed and --resume are set aside compile the
    same programs (a seed is a traced value, not a shape). Runs that turn the compile
    cache off (--compile-cache '') have nothing to read and wait for none."""
    leaders, first = {}, {}
    for name, flags in runs:
        key, skip = [], False
        for token in flags:
            if skip:
                skip = False
            elif token in ("--seed", "--see"):
                skip = True
            elif not token.startswith(("--seed=", "--see=")) and not gives_flag([token], "--resume", "--r"):
                key.append(token)
        if _cache_off(flags):
            continue
        leader = first.setdefault(tuple(key), name)
        if leader != name:
            leaders[name] = leader
    return leaders


def _cache_off(flags: list[str]) -> bool:
    """Whether train.py, given ``flags``, runs without the compile cache: its last
    --compile-cache (or an abbreviation argparse accepts) is '', or there is none and
    GPSJAX_COMPILE_CACHE is set to ''."""
    value = os.environ.get("GPSJAX_COMPILE_CACHE")
    for index, token in enumerate(flags):
        name, equals, given = token.partition("=")
        if gives_flag([name], "--compile-cache", "--com"):
            value = given if equals else (flags[index + 1] if index + 1 < len(flags) else None)
    return value == ""


def _metrics_rows(directory: str) -> int:
    from gpsjax.run import run_files

    try:
        with open(os.path.join(directory, run_files.METRICS)) as lines:
            return sum(1 for line in lines if line.strip())
    except OSError:
        return 0


def _holds_run(output: str, name: str) -> bool:
    from gpsjax.run import run_files

    return run_files.is_run_directory(os.path.join(output, name))


if __name__ == "__main__":
    sys.exit(main())
