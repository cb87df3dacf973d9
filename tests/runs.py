"""Helpers shared by the tests that drive scripts/train.py."""

from gpsjax import experiment


def metric_rows(directory):
    """A run's metrics rows without the wall-clock field (which differs between runs)."""
    rows = experiment.read_metrics(directory)
    for row in rows:
        row.pop("seconds")
    return rows
