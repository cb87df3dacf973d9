"""The suite's own scheduling (tests/conftest.py)."""

import pathlib

import conftest

TESTS = pathlib.Path(__file__).resolve().parent


def test_every_longest_first_file_exists_and_is_named_once():
    # A file renamed or moved out from under the list would silently fall back to the
    # collected order, and the slow tail it exists to prevent would come back.
    names = conftest.LONGEST_FIRST
    assert len(set(names)) == len(names)
    assert [n for n in names if not (TESTS / n).is_file()] == []


def test_the_longest_files_are_collected_first(request):
    files = [p.relative_to(TESTS).as_posix() for p in dict.fromkeys(item.path for item in request.session.items)]
    # Those of the list this run holds (-m "not slow" leaves some out), in the list's order.
    present = [name for name in conftest.LONGEST_FIRST if name in files]
    assert files[:len(present)] == present
