"""scripts/profile_sim.py's trace summary, on a hand-made perfetto trace with known sums."""

import gzip
import json

import pytest

from scripts import profile_sim


def _trace():
    meta = [
        dict(ph="M", name="process_name", pid=1, args=dict(name="/device:GPU:0")),
        dict(ph="M", name="process_name", pid=7, args=dict(name="/host:CPU")),
    ]
    kernels = [  # stream 14: the busy one; durations in microseconds
        dict(ph="X", pid=1, tid=14, ts=0, dur=2.0, name="loop_add_fusion.3"),
        dict(ph="X", pid=1, tid=14, ts=3, dur=4.0, name="loop_add_fusion.17"),
        dict(ph="X", pid=1, tid=14, ts=8, dur=6.0, name="void potrf_cta_lower_batch<float>"),
        dict(ph="X", pid=1, tid=14, ts=15, dur=8.0, name="input_scatter_fusion"),
    ]
    other = [
        dict(ph="X", pid=1, tid=99, ts=0, dur=100.0, name="MemcpyD2D"),  # a quieter stream
        dict(ph="X", pid=7, tid=1, ts=0, dur=500.0, name="python"),  # host work
        dict(ph="X", pid=7, tid=1, ts=1, dur=500.0, name="python"),
        dict(ph="X", pid=7, tid=1, ts=2, dur=500.0, name="python"),
        dict(ph="X", pid=7, tid=1, ts=3, dur=500.0, name="python"),
        dict(ph="X", pid=7, tid=1, ts=4, dur=500.0, name="python"),
    ]
    return dict(traceEvents=meta + kernels + other)


def test_summary_of_the_busiest_device_stream():
    kernels = profile_sim.device_kernels(_trace())
    assert [e["dur"] for e in kernels] == [2.0, 4.0, 6.0, 8.0]  # not the host, not stream 99
    s = profile_sim.summarise(kernels, physics_steps=2)
    assert s["kernels_per_step"] == 2.0
    assert s["mean_kernel_us"] == pytest.approx(5.0)
    assert s["busy_us_per_step"] == pytest.approx(10.0)
    assert s["linalg_percent"] == pytest.approx(30.0)  # potrf: 6 of 20
    assert s["scatter_gather_percent"] == pytest.approx(40.0)
    assert s["top"][0] == ("input_scatter_fusion", 1, 8.0)
    assert ("loop_add_fusion", 2, 6.0) in s["top"]  # instance numbers folded into one family


def test_summarise_cli_and_bad_trace(tmp_path, capsys):
    good = tmp_path / "t.perfetto.json.gz"
    with gzip.open(good, "wt") as f:
        json.dump(_trace(), f)
    assert profile_sim.main(["--summarise", str(good), "--T", "1", "--substeps", "2"]) == 0
    assert "2 device kernels per physics step" in capsys.readouterr().out
    bad = tmp_path / "bad.json.gz"
    bad.write_bytes(b"not gzip")
    with pytest.raises(SystemExit) as err:
        profile_sim.main(["--summarise", str(bad)])
    assert err.value.code == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def _kernel(dur):
    return dict(ph="X", pid=1, tid=14, ts=0, dur=dur, name="loop_add_fusion.3")


_DEVICE = dict(ph="M", name="process_name", pid=1, args=dict(name="/device:GPU:0"))


@pytest.mark.parametrize("trace, says", [
    ([_DEVICE, _kernel(2.0)], "is malformed: it is not a JSON object with a traceEvents list"),
    (dict(traceEvents=[_DEVICE, _kernel("5")]), "is malformed: kernel 'loop_add_fusion.3' has duration '5'"),
    (dict(traceEvents=[_DEVICE, dict(ph="X", pid=1, ts=0, dur=1.0, name="k")]), "is malformed: a process or "
                                                                                  "device event has no 'tid'"),
    (dict(traceEvents=[_DEVICE, _kernel(0), _kernel(0.0)]), "no timed kernels in the trace"),
])
def test_a_malformed_or_untimed_trace_gets_one_line_and_no_summary(tmp_path, capsys, trace, says):
    # Once a TypeError (a list, a string duration), a KeyError, a ZeroDivisionError (all 0 us).
    path = tmp_path / "t.perfetto.json.gz"
    with gzip.open(path, "wt") as f:
        json.dump(trace, f)
    good = tmp_path / "good.perfetto.json.gz"
    with gzip.open(good, "wt") as f:
        json.dump(_trace(), f)
    with pytest.raises(SystemExit) as err:
        profile_sim.main(["--summarise", str(good), str(path)])
    assert err.value.code == 2
    captured = capsys.readouterr()
    assert captured.out == ""  # the good trace's summary waits until every trace is read
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and ": error: " in lines[0] and str(path) in lines[0] and says in lines[0], lines


def _out_refused(monkeypatch, capsys, out, says):
    monkeypatch.setattr(profile_sim, "profile", lambda *args: pytest.fail("profiled into a refused --out"))
    with pytest.raises(SystemExit) as err:
        profile_sim.main(["--scenes", "cuboid", "--out", str(out)])
    assert err.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and says in lines[0], lines


def test_an_out_that_is_a_file_is_refused_before_profiling(tmp_path, monkeypatch, capsys):
    # Once a FileExistsError from os.makedirs.
    (tmp_path / "afile").write_text("")
    _out_refused(monkeypatch, capsys, tmp_path / "afile", "exists and is not a directory")
    _out_refused(monkeypatch, capsys, tmp_path / "afile" / "deeper", f"{tmp_path / 'afile'} is not a directory")


@pytest.mark.parametrize("earlier", ["cuboid.perfetto.json.gz", "cuboid-trace"])
def test_an_earlier_profile_is_neither_overwritten_nor_added_to(tmp_path, monkeypatch, capsys, earlier):
    (tmp_path / "cylinder.perfetto.json.gz").write_text("")  # another scene's: not in the way
    if earlier.endswith("-trace"):
        (tmp_path / earlier).mkdir()
    else:
        (tmp_path / earlier).write_text("kept")
    _out_refused(monkeypatch, capsys, tmp_path, f"{tmp_path / earlier} already exists")
    if not earlier.endswith("-trace"):
        assert (tmp_path / earlier).read_text() == "kept"
