"""The documents against what they claim: every number of docs/results.md's tables equals
its metrics file, every file under docs/figures/ is shown or named by a document, every
figure a document links exists, and the folder stays small (issue 43)."""

import gzip
import json
import os
import re

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FIGURES = os.path.join(ROOT, "docs", "figures")
# The documents a user reads; docs/experiments.md is the history and may name files that
# now live only in git history, so it does not count as a reference nor is checked for them.
DOCUMENTS = ["README.md"] + [os.path.join("docs", name) for name in
                             ("results.md", "performance.md", "reliability.md", "algorithm.md", "model.md")]
MAX_FIGURES_BYTES = 5 * 2 ** 20

# (metrics file under docs/figures/, key, iteration as the file counts it (from 0), value as
# docs/results.md prints it: 3 significant digits). Each row of a results table: the first
# and the last iteration's local / seen / unseen error.
NUMBERS = json.load(open(os.path.join(os.path.dirname(os.path.abspath(__file__)), "results_numbers.json")))


def _text(path):
    return open(os.path.join(ROOT, path), encoding="utf-8").read()


def _rows(name):
    # A run's full metrics file can be kept gzipped (a 64-condition run's is ~0.6 MB plain).
    path = os.path.join(FIGURES, name)
    with (gzip.open(path, "rt") if name.endswith(".gz") else open(path)) as lines:
        return [json.loads(line) for line in lines if line.strip()]


@pytest.mark.parametrize("name, key, iteration, printed", NUMBERS,
                         ids=[f"{n}:{k}:{i}" for n, k, i, _ in NUMBERS])
def test_a_reported_number_is_its_metrics_file(name, key, iteration, printed):
    rows = [row for row in _rows(name) if row["iteration"] == iteration]
    assert len(rows) == 1, f"{name} has {len(rows)} rows of iteration {iteration}"
    assert f"{rows[0][key]:.3g}" == printed, (name, key, iteration, rows[0][key])


def test_every_checked_number_is_in_the_report():
    report = _text(os.path.join("docs", "results.md"))
    for name, key, iteration, printed in NUMBERS:
        assert name in report, name
        # As a whole number in the table of its file, not as a digit run of another.
        row = next(line for line in report.splitlines() if name in line and line.startswith("|"))
        assert re.search(rf"(?<![\d.]){re.escape(printed)}(?![\d])", row), (name, printed, row)


def test_every_figure_file_is_referenced_and_every_reference_exists():
    texts = {path: _text(path) for path in DOCUMENTS}
    together = "\n".join(texts.values())
    unreferenced = [name for name in sorted(os.listdir(FIGURES)) if name not in together]
    assert not unreferenced, f"files under docs/figures/ that no document names: {unreferenced}"
    for path, text in texts.items():
        for link in re.findall(r"figures/([\w./{},*<>-]+[\w/])", text):
            if any(c in link for c in "{}*<>"):  # a pattern, e.g. cuboid-defaults-s{0,1,2}
                continue
            assert os.path.exists(os.path.join(FIGURES, link)), f"{path} names figures/{link}, which is missing"


def test_the_figures_folder_stays_small():
    size = sum(os.path.getsize(os.path.join(folder, name))
               for folder, _, names in os.walk(FIGURES) for name in names)
    assert size < MAX_FIGURES_BYTES, f"docs/figures/ holds {size / 2 ** 20:.1f} MiB (at most 5)"


def test_the_fixed_set_evaluations_are_their_files():
    """The 1,000-placement tables' mean error, median (where a table gives it), success and
    boxes dropped per 100 (where it gives them): the 'global policy, unseen' row of each
    evaluate.py output it names ({last,best} is two files), read by its column names, the
    error being the headline metric of the task the file names."""
    import tasks

    report = _text(os.path.join("docs", "results.md"))
    rows = [line for line in report.splitlines() if line.startswith("|") and "eval1000.txt" in line]
    assert rows
    for row in rows:
        name = re.search(r"`([^`]+eval1000\.txt)`", row).group(1)
        cells = [cell.strip() for cell in row.strip("|").split("|")]
        for which, cell in zip(("last", "best"), cells[1:3]):
            mean, median, success, dropped = re.match(
                r"([\d.]+)(?: / ([\d.]+))? / ([\d.]+) %(?: \(([\d.]+) dropped\))?", cell).groups()
            lines = open(os.path.join(FIGURES, name.replace("{last,best}", which))).read().splitlines()
            headline = tasks.get(lines[0].split()[0]).headline  # "cuboid run DIR after 80 iterations ..."
            header = next(line for line in lines if line.split()[:1] == ["conditions"])
            # "median final_marker_error_cm" is one column; the data rows lead with
            # "global policy, unseen 1000 unseen", five words for the header's "conditions".
            names = re.sub(r"median (\S+)", r"median_\1", header).split()[1:]
            unseen = next(line for line in lines if line.startswith("global policy, unseen"))
            column = dict(zip(names, unseen.split()[5:], strict=True))
            assert f"{float(column[headline]):.2f}" == mean, (name, which, headline)
            assert f"{100 * float(column['success']):.1f}" == success, (name, which)
            if median is not None:
                assert column[f"median_{headline}"] == median, (name, which, column)
            if dropped is not None:
                assert f"{100 * float(column['dropped_fraction']):.1f}" == dropped, (name, which, column)


def test_the_readme_results_are_the_reports():
    """Each decimal number of the README's results table is one of docs/results.md's, which
    the tests above tie to their files."""
    readme = _text("README.md")
    table = readme[readme.index("## Results"):].split("\n\n")[2]
    report = _text(os.path.join("docs", "results.md"))
    numbers = re.findall(r"(?<![\w.])\d+\.\d+(?![\w.])", table)
    assert len(numbers) > 10, table
    missing = [n for n in numbers if not re.search(rf"(?<![\d.]){re.escape(n)}(?![\d])", report)]
    assert not missing, f"README numbers not in docs/results.md: {missing}"
