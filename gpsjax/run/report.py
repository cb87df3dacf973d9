"""What a run looks like to a reader: its problem counters (progress line and summary),
the learning-curve plot and the summary table.

Everything here reads rows of metrics.jsonl and best.json (gpsjax.run.run_files) and writes
at most the plot; nothing here changes what a run computes.
"""

from __future__ import annotations

import os
from typing import Optional

import numpy as np

from gpsjax.run.run_files import BEST, METRICS, PLOT, best_row, read_metrics


# Counters that are zero when every part of an iteration did its job; a non-zero one
# means that part was skipped or patched over (the run goes on, but may learn nothing),
# so the progress line and the summary show them instead of leaving them to
# metrics.jsonl. One place: (metrics key, short label for the progress line, words for the
# summary). A key a row lacks (an older run, a counter added later) is skipped, and any
# other key ending in _failures or _fallbacks is shown under its own name.
PROBLEM_COUNTERS = (
    ("invalid_samples", "invalid", "invalid (diverged) training samples"),
    ("invalid_policy_samples", "pol_invalid", "invalid (diverged) policy samples (policy_samples)"),
    ("trajopt_fallbacks", "fallbacks", "dual-search fallbacks (controller kept)"),
    # A matrix that had to be repaired to positive definite is a problem on every task.
    ("pd_repairs", "pd_repairs", "non-positive-definite matrices repaired"),
    ("dynamics_fit_failures", "fit_fail", "dynamics-fit failures"),
    ("dynamics_prior_failures", "dyn_prior_fail", "dynamics-prior failures"),
    ("policy_prior_failures", "pol_prior_fail", "policy-prior failures"),
    ("policy_dropped_samples", "dropped", "dropped policy samples"),
    ("policy_kl_nonfinite", "kl_nan", "time steps with a non-finite policy KL"),
    ("policy_loss", "loss_nan", "non-finite policy loss"),  # counted 1 when NaN/inf
    ("local_invalid", "eval_local_invalid", "diverged local-controller evaluations"),
    ("policy_train_invalid", "eval_seen_invalid", "diverged policy rollouts, seen conditions"),
    ("policy_test_invalid", "eval_unseen_invalid", "diverged policy rollouts, unseen conditions"),
    ("policy_validation_invalid", "eval_val_invalid", "diverged policy rollouts, validation conditions"),
    # The S-step's last fit, evaluated beside a deployed moving average (policy_average_decay).
    ("last_fit_train_invalid", "eval_fit_seen_invalid", "diverged last-fit rollouts, seen conditions"),
    ("last_fit_test_invalid", "eval_fit_unseen_invalid", "diverged last-fit rollouts, unseen conditions"),
    ("last_fit_validation_invalid", "eval_fit_val_invalid", "diverged last-fit rollouts, validation conditions"),
)
_NON_FINITE_COUNTED = ("policy_loss",)  # a value, not a count: 1 when non-finite


def problems(row: dict) -> dict:
    """{metrics key: count} of the row's non-zero problem counters (PROBLEM_COUNTERS, in
    that order, then unlisted *_failures / *_fallbacks keys); empty for a healthy iteration.
    Per-condition lists are summed."""
    known = [key for key, _, _ in PROBLEM_COUNTERS]
    extra = sorted(k for k in row if k.endswith(("_failures", "_fallbacks")) and k not in known)
    found = {}
    for key in known + extra:
        if key not in row or row[key] is None:
            continue
        values = np.asarray(row[key], dtype=float)
        if key in _NON_FINITE_COUNTED:
            count = float(np.sum(~np.isfinite(values)))
        else:
            # A NaN counter still says something went wrong: count it as one.
            count = float(np.sum(np.where(np.isfinite(values), values, 1.0)))
        if count:
            found[key] = int(count) if count == int(count) else count
    return found


def problem_status(row: dict) -> str:
    """The progress line's short form of problems(row): "fallbacks=3 dropped=12", or ""."""
    labels = {key: short for key, short, _ in PROBLEM_COUNTERS}
    return " ".join(f"{labels.get(k, k)}={v}" for k, v in problems(row).items())


def problem_summary(rows: list[dict]) -> list[str]:
    """Summary lines: per counter, its total over the rows, in how many iterations it was
    non-zero and the last one; a single line saying so when every counter stayed zero."""
    words = {key: text for key, _, text in PROBLEM_COUNTERS}
    totals, seen, last = {}, {}, {}
    for row in rows:
        for key, count in problems(row).items():
            totals[key] = totals.get(key, 0) + count
            seen[key] = seen.get(key, 0) + 1
            last[key] = row["iteration"] + 1
    if not totals:
        return ["problem counters: all zero (no fallbacks, fit failures, dropped samples or NaN losses)"]
    lines = [f"WARNING: problems in {len({r['iteration'] for r in rows if problems(r)})} of {len(rows)} "
             f"iterations (details per iteration in {METRICS}):"]
    for key, total in totals.items():
        amount = "" if key in _NON_FINITE_COUNTED else f"{total:g} "
        lines.append(f"  {amount}{words.get(key, key)}: in {seen[key]} iteration(s), last in iteration {last[key]}")
    return lines


CURVES = (("local", "local controllers"), ("policy_train", "global policy, seen"),
          ("policy_test", "global policy, unseen"))


def plot_learning_curve(directory: str, task) -> str:
    """Cost, headline metric and the task's ``plot_metrics`` per iteration for the three
    evaluations (thesis Fig. 11, Fig. 18)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_metrics(directory)
    path = os.path.join(directory, PLOT)
    if not rows:
        return path
    figure = learning_curve_figure(task, rows, best_row(rows, directory))
    figure.savefig(path + ".tmp.png", dpi=110)
    plt.close(figure)
    os.replace(path + ".tmp.png", path)
    return path


def learning_curve_figure(task, rows: list[dict], best: Optional[dict] = None):
    """The matplotlib figure plot_learning_curve saves (``best``: the best_row to mark)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    iterations = [r["iteration"] + 1 for r in rows]
    # The cost, the headline, then one panel per further metric the task names (thesis
    # Fig. 18 shows four); at most three panels a row.
    names = [task.headline] + [m for m in task.plot_metrics if m != task.headline]
    columns = min(len(names) + 1, 3)
    grid_rows = -(-(len(names) + 1) // columns)
    figure, grid = plt.subplots(grid_rows, columns, figsize=(5 * columns, 3.8 * grid_rows), squeeze=False)
    axes = list(grid.reshape(-1))
    for unused in axes[len(names) + 1:]:
        figure.delaxes(unused)
    axes = axes[:len(names) + 1]
    for key, label in CURVES:
        axes[0].plot(iterations, [r[f"{key}_cost"] for r in rows], marker=".", label=label)
        for axis, name in zip(axes[1:], names):
            axis.plot(iterations, [r.get(f"{key}_{name}", np.nan) for r in rows], marker=".", label=label)
    if best is not None:
        for axis, name in zip(axes[1:], names):
            axis.plot(iterations, [r.get(f"policy_validation_{name}", np.nan) for r in rows],
                      linestyle=":", color="gray", label="global policy, validation")
        for axis in axes:
            axis.axvline(best["iteration"] + 1, color="gray", alpha=0.4, linewidth=1)
    axes[0].set_ylabel("cost (mean action rollouts)")
    axes[0].set_yscale("log" if all(r[f"{k}_cost"] > 0 for r in rows for k, _ in CURVES) else "linear")
    for axis, name in zip(axes[1:], names):
        axis.set_ylabel(name.replace("_", " "))
        # Errors span sub-degree to tens of degrees: a log axis keeps both readable.
        values = [r.get(f"{k}_{name}", np.nan) for r in rows for k, _ in CURVES]
        axis.set_yscale("log" if all(v > 0 for v in values) else "linear")
    for axis in axes:
        axis.set_xlabel("iteration")
        axis.xaxis.set_major_locator(MaxNLocator(integer=True))  # no 1.5th iteration
        axis.grid(alpha=0.3)
    axes[1].legend()
    figure.suptitle(f"{task.name}: {task.description}")
    figure.tight_layout()
    return figure


def summary_table(task, rows: list[dict], directory: Optional[str] = None) -> str:
    """A plain-text table of the last iteration's results, the problem counters over all
    rows (so a run whose every update fell back does not read like one that learned), and
    the best validation iteration when ``directory`` (the run's) has one."""
    if not rows:
        return "(no iterations)"
    # A value a row lacks (a hand-edited file, a metric added since) prints as nan.
    value = lambda row, key: row.get(key, float("nan"))
    last = rows[-1]
    lines = [f"after iteration {last['iteration'] + 1}, {sum(r.get('seconds', 0.0) for r in rows):.1f} s in total",
             f"{'':24s} {'cost':>12s} {task.headline:>22s}"]
    for key, label in CURVES:
        lines.append(f"{label:24s} {value(last, f'{key}_cost'):12.4g} {value(last, f'{key}_{task.headline}'):22.4g}")
    lines.extend(problem_summary(rows))
    best = best_row(rows, directory)
    if best is not None:
        lines.append(f"best validation iteration {best['iteration'] + 1} (saved in {BEST}/): "
                     f"validation {value(best, f'policy_validation_{task.headline}'):.4g}, "
                     f"unseen {value(best, f'policy_test_{task.headline}'):.4g}, "
                     f"seen {value(best, f'policy_train_{task.headline}'):.4g}")
    return "\n".join(lines)
