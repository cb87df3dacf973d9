"""scripts/render.py: refusals of bad input, and (where offscreen OpenGL works) real frames.

The pointmass run is trained for one iteration (it has no scene, so rendering it must be
refused); the finger run is an untrained one (initial GPS state saved as checkpoint 1),
which is enough to exercise loading, the recorded MJX rollout and the renderer on CPU.
"""

import json
import os
import sys

import numpy as np
import pytest

import tasks
from gpsjax.run import checkpoint, experiment, run_files
from gpsjax.allegro import hand
from scripts import render, train

# MJX compiles or whole training processes: `pytest -m "not slow"` skips them.
pytestmark = pytest.mark.slow


def _gl_backend():
    """The backend render.py would use, or None (without touching this process's GL)."""
    requested = os.environ.get("MUJOCO_GL", "").strip().lower()
    for backend in (requested,) if requested else render.GL_CANDIDATES:
        if render._probe(backend) is None:
            return backend
    return None


GL = _gl_backend()
needs_gl = pytest.mark.skipif(GL is None, reason="no offscreen OpenGL backend works here: install libegl1 "
                                                 "(EGL) or libosmesa6 (OSMesa)")


def _one_line_exit(capsys, argv, code=2):
    with pytest.raises(SystemExit) as exit_info:
        render.main(argv)
    assert exit_info.value.code == code
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    return err


@pytest.fixture(scope="module")
def pointmass_run(tmp_path_factory):
    directory = str(tmp_path_factory.mktemp("render") / "pointmass")
    # test_train_cli's and test_reliability's sizes, so that the suite's compile cache (conftest)
    # usually holds the program: this run only has to exist.
    assert train.main(["--task", "pointmass", "--iterations", "1", "--test-conditions", "8", "--no-progress",
                       "--output", directory]) == 0
    return directory


@pytest.fixture(scope="module")
def finger_run(tmp_path_factory):
    directory = str(tmp_path_factory.mktemp("render") / "finger")
    run = experiment.build_run(directory, tasks.get("finger"), 0, dict(iterations=1, T=4, conditions=1, samples=1,
                                                            policy_hidden=(8,)), 1)
    run_files.prepare_directory(run, resume=False)
    checkpoint.save(os.path.join(directory, run_files.CHECKPOINTS), 1, run.state)
    return directory


def test_missing_or_corrupt_run_directory(tmp_path, capsys):
    assert "not a run directory" in _one_line_exit(capsys, [str(tmp_path / "nowhere")])
    assert "no run record" in _one_line_exit(capsys, [str(tmp_path)])
    (tmp_path / "run.json").write_text("{not json")
    assert "unreadable" in _one_line_exit(capsys, [str(tmp_path)])
    (tmp_path / "run.json").write_text('{"task": "juggling"}')
    assert "run.json is malformed: it has no seed" in _one_line_exit(capsys, [str(tmp_path)])
    from gpsjax.iteration.config import GPSConfig

    record = {"task": "juggling", "seed": 0, "config": GPSConfig().to_dict()}
    (tmp_path / "run.json").write_text(json.dumps(record))
    assert f"{tmp_path / 'run.json'}: unknown task 'juggling'" in _one_line_exit(capsys, [str(tmp_path)])


@pytest.mark.parametrize("args, message", [
    (["--conditions", "0"], "positive"),
    (["--fps", "nan"], "positive"),
    (["--width", "two"], "not an integer"),
    (["--output", "video.avi"], ".mp4 or .gif"),
])
def test_bad_arguments(args, message, tmp_path, capsys):
    assert message in _one_line_exit(capsys, [str(tmp_path), *args])


@pytest.mark.parametrize("suffix, fps, message", [
    # 0.001 and 1e-9 were an OverflowError from pillow after the whole render (and a
    # .partial.gif left behind); 1e9 and 60 wrote GIFs that viewers play at 10 fps.
    (".gif", "0.001", "a .gif plays at 0.00153 to 50 fps, got 0.001"),
    (".gif", "1e-9", "a .gif plays at 0.00153 to 50 fps, got 1e-09"),
    (".gif", "1e9", "a .gif plays at 0.00153 to 50 fps, got 1e+09"),
    (".gif", "60", "got 60"),
    # imageio-ffmpeg passes the rate to two decimals: 0.00, which ffmpeg refuses.
    (".mp4", "0.001", "an .mp4 is written at 0.01 to 1e+06 fps"),
    (".mp4", "2e6", "an .mp4 is written at 0.01 to 1e+06 fps"),
])
def test_a_frame_rate_the_video_cannot_hold_is_refused_first(suffix, fps, message, tmp_path, capsys):
    # The run directory is empty: the rate is refused before it is read.
    err = _one_line_exit(capsys, [str(tmp_path), "--output", str(tmp_path / f"clip{suffix}"), "--fps", fps])
    assert message in err
    assert os.listdir(tmp_path) == []
    assert render.fps_problem(".gif", 50) is None and render.fps_problem(".gif", render.GIF_MIN_FPS) is None
    assert render.fps_problem(".gif", float(render.GIF_MIN_FPS_SHOWN)) is None  # the range the message gives


def test_an_output_that_cannot_be_written_is_refused_first(tmp_path, capsys):
    afile = tmp_path / "afile"
    afile.write_text("keep")
    # A file as the directory was "the directory ... does not exist".
    for flag, name in (("--output", "clip.gif"), ("--final-frame", "still.png")):
        err = _one_line_exit(capsys, [str(tmp_path), flag, str(afile / name)])
        assert f"cannot write {afile / name}: {afile} is a file, not a directory" in err
        err = _one_line_exit(capsys, [str(tmp_path), flag, str(tmp_path / "nodir" / name)])
        assert f"its directory {tmp_path / 'nodir'} does not exist" in err
        if sys.platform.startswith("linux"):  # read-only for root too, unlike a chmod
            assert "its directory /proc is not writable" in _one_line_exit(capsys, [str(tmp_path), flag,
                                                                                    f"/proc/{name}"])
    assert sorted(os.listdir(tmp_path)) == ["afile"] and afile.read_text() == "keep"


def _frames(count, same=False):
    rng = np.random.default_rng(0)
    first = rng.integers(0, 255, (12, 16, 3), dtype=np.uint8)
    return [first if same else rng.integers(0, 255, (12, 16, 3), dtype=np.uint8) for _ in range(count)]


def test_a_failed_gif_write_leaves_no_file(tmp_path, monkeypatch):
    path = str(tmp_path / "clip.gif")
    # The probe's rate: pillow's OverflowError at close left .clip.gif.<pid>.partial.gif.
    with pytest.raises(ValueError, match="a .gif plays at"):
        render.write_video(path, iter(_frames(3)), fps=0.001)
    assert os.listdir(tmp_path) == []
    # A rate a GIF holds, but pillow merges identical frames into one of their summed delay.
    # (200 s a frame: three in a row fit 16 bits of hundredths, four do not).
    with pytest.raises(ValueError, match="4 identical frames in a row at 0.005 fps"):
        render.write_video(path, iter(_frames(5, same=True)), fps=0.005)
    assert os.listdir(tmp_path) == []

    def failing():
        yield from _frames(2)
        raise RuntimeError("renderer died")

    with pytest.raises(RuntimeError, match="renderer died"):
        render.write_video(path, failing(), fps=10)
    assert os.listdir(tmp_path) == []

    def no_room(source, destination):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(render.os, "replace", no_room)  # the move into place fails
    with pytest.raises(OSError, match="No space left"):
        render.write_video(path, iter(_frames(2)), fps=10)
    assert os.listdir(tmp_path) == []


def test_a_gif_holds_whole_hundredths_of_a_second(tmp_path):
    from PIL import Image

    path = str(tmp_path / "clip.gif")
    assert render.write_video(path, iter(_frames(3)), fps=30) == 3
    with Image.open(path) as gif:
        assert gif.n_frames == 3 and gif.info["duration"] == 30  # ms: 3 cs, 33.3 fps
    assert render.written_fps(".gif", 30) == pytest.approx(100 / 3)  # what the summary line says
    assert render.written_fps(".gif", 50) == 50 and render.written_fps(".gif", 0.01) == 0.01
    assert render.written_fps(".mp4", 1 / 3) == 0.33 and render.written_fps(".mp4", 29.97) == 29.97


def test_task_without_scene_is_refused(pointmass_run, capsys):
    err = _one_line_exit(capsys, [pointmass_run, "--no-progress"])
    assert "pointmass" in err and "no MuJoCo scene" in err
    assert not any(name.startswith("policy.") for name in os.listdir(pointmass_run))


def test_saving_a_rollout_ignores_a_mujoco_gl_that_cannot_work(finger_run, tmp_path):
    """--save-rollout draws nothing, so a MUJOCO_GL naming no usable backend (MuJoCo's
    import fails on one) does not stop it: in a fresh process a finger run without a
    checkpoint gets past MuJoCo's import and is refused for its own reason, in one line."""
    import subprocess
    import sys

    broken = tmp_path / "broken"
    os.makedirs(broken)
    (broken / "run.json").write_text(open(os.path.join(finger_run, "run.json")).read())
    script = os.path.join(os.path.dirname(render.__file__), "render.py")
    env = dict(os.environ, MUJOCO_GL="no-such-backend")
    saving = subprocess.run([sys.executable, script, str(broken), "--save-rollout", str(tmp_path / "r.npz")],
                            env=env, capture_output=True, text=True, timeout=300)
    err = saving.stderr.strip()
    assert saving.returncode == 2 and len(err.splitlines()) == 1 and "checkpoint" in err, err[-2000:]
    # Rendering needs the backend, so there the same variable is the one-line environment error.
    drawing = subprocess.run([sys.executable, script, str(broken), "--final-frame", str(tmp_path / "f.png")],
                             env=env, capture_output=True, text=True, timeout=300)
    err = drawing.stderr.strip()
    assert drawing.returncode == 1 and len(err.splitlines()) == 1 and "MUJOCO_GL=no-such-backend" in err, err[-2000:]


def test_existing_output_is_not_overwritten(pointmass_run, tmp_path, capsys):
    existing = tmp_path / "clip.gif"
    existing.write_bytes(b"keep me")
    err = _one_line_exit(capsys, [pointmass_run, "--output", str(existing)])
    assert "already exists" in err and "--overwrite" in err
    assert existing.read_bytes() == b"keep me"


@pytest.mark.skipif(render.mp4_available(), reason="imageio-ffmpeg is installed")
def test_mp4_without_ffmpeg_is_an_environment_error(pointmass_run, tmp_path, capsys):
    err = _one_line_exit(capsys, [pointmass_run, "--output", str(tmp_path / "clip.mp4")], code=1)
    assert "imageio-ffmpeg" in err


@needs_gl
def test_host_render_writes_every_frame_of_a_finger_trajectory(tmp_path):
    import imageio.v3 as iio

    render.select_gl_backend()
    mj_model, _ = hand.load_hand(hand.scene_path("finger"))
    frames = 7
    qpos = np.tile(mj_model.qpos0, (frames, 1))
    # Close every hand joint from 0 to 1 rad: each frame differs from the one before.
    qpos[:, hand.hand_qpos_index(mj_model)] = np.linspace(0.0, 1.0, frames)[:, None]
    path = str(tmp_path / "finger.gif")
    count = render.write_video(path, render.render_frames(mj_model, qpos, width=96, height=72, progress=False),
                               fps=25)
    assert count == frames and os.path.exists(path)
    assert not [name for name in os.listdir(tmp_path) if "partial" in name]
    video = iio.imread(path, index=None)
    assert video.shape == (frames, 72, 96, 3)
    assert all(frame.std() > 5 for frame in video), "blank frame"  # a hand on the background
    assert all(np.abs(video[i + 1].astype(int) - video[i]).mean() > 0.1 for i in range(frames - 1))


@needs_gl
def test_render_script_on_a_finger_run(finger_run, capsys):
    import imageio.v3 as iio

    assert render.main([finger_run, "--conditions", "2", "--seed", "5", "--width", "96", "--height", "72",
                        "--output", os.path.join(finger_run, "policy.gif"), "--no-progress", "--taxels"]) == 0
    out = capsys.readouterr().out
    assert "wrote" in out and "clip 2: final_joint_error_deg=" in out and "green ghost" in out
    assert "taxels reading >= 0.001 N are dots on the fingertips" in out  # on request also for finger
    video = iio.imread(os.path.join(finger_run, "policy.gif"), index=None)
    # 2 clips x (T + 1) frames; pillow merges identical consecutive frames, and the
    # untrained policy moves the hand, so none are.
    assert video.shape == (2 * 5, 72, 96, 3) and video.std() > 5
    # --final-frame: each clip's final state, the same rollout as the video's (same seed and
    # program): each PNG is nearest to its own clip's last frame of all ten (GIF colours are
    # quantised, so near, not equal).
    still = os.path.join(finger_run, "final.png")
    assert render.main([finger_run, "--conditions", "2", "--seed", "5", "--width", "96", "--height", "72",
                        "--final-frame", still, "--no-progress", "--taxels"]) == 0
    out = capsys.readouterr().out
    assert "the final state of 2 clip(s)" in out
    direct_lines = [line for line in out.splitlines() if line.startswith("clip ")]
    for clip in (1, 2):
        picture = iio.imread(os.path.join(finger_run, f"final-{clip}.png"))
        assert picture.shape == (72, 96, 3)
        distance = np.abs(video.astype(float) - picture).mean(axis=(1, 2, 3))
        assert distance.argmin() == 5 * clip - 1, distance
    assert "already exists" in _one_line_exit(capsys, [finger_run, "--conditions", "2", "--final-frame", still])
    assert "must end in .png" in _one_line_exit(capsys, [finger_run, "--final-frame", still + ".gif"])
    assert "already exists" in _one_line_exit(capsys, [finger_run, "--output",
                                                       os.path.join(finger_run, "policy.gif")])
    # The same rollout simulated where no OpenGL works (the backend probe made to fail) and
    # saved (--save-rollout), then rendered from the file with MuJoCo alone: the same final
    # frames pixel for pixel, and the same clip metrics.
    saved = os.path.join(finger_run, "rollout.npz")

    def no_opengl():
        raise render.EnvironmentProblem("no offscreen OpenGL here")

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(render, "select_gl_backend", no_opengl)
        assert render.main([finger_run, "--conditions", "2", "--seed", "5", "--save-rollout", saved]) == 0
    out = capsys.readouterr().out
    assert f"wrote {saved}: 2 clip(s) x 5 states" in out
    assert not [name for name in os.listdir(finger_run) if "partial" in name]
    assert [line for line in out.splitlines() if line.startswith("clip ")] == direct_lines
    replayed = os.path.join(finger_run, "replayed.png")
    assert render.main([saved, "--width", "96", "--height", "72", "--final-frame", replayed, "--no-progress",
                        "--taxels"]) == 0
    out = capsys.readouterr().out
    assert [line for line in out.splitlines() if line.startswith("clip ")] == direct_lines
    for clip in (1, 2):
        np.testing.assert_array_equal(iio.imread(os.path.join(finger_run, f"replayed-{clip}.png")),
                                      iio.imread(os.path.join(finger_run, f"final-{clip}.png")))


def test_saved_rollout_misuse_is_one_line(finger_run, tmp_path, capsys):
    """A saved rollout (render.py --save-rollout's .npz; here one written by hand) holds its
    own conditions and has no run directory to write to; what is no such file is refused
    before any simulation or rendering, with one line and exit 2."""
    saved, png = str(tmp_path / "rollout.npz"), str(tmp_path / "f.png")
    clips, states = 2, 5
    np.savez(saved, task=np.array("finger"), iteration=np.array(1), qpos=np.zeros((clips, states, 3)),
             mocap_pos=np.zeros((clips, states, 0, 3)), mocap_quat=np.zeros((clips, states, 0, 4)),
             time=np.zeros((clips, states)), taxels=np.zeros((clips, states, 23)), valid=np.ones(clips, bool),
             clip_lines=np.array(["a", "b"]))
    for argv, message in [
        ([saved, "--conditions", "3", "--final-frame", png], "holds its own"),
        ([saved, "--seed", "3", "--final-frame", png], "holds its own"),
        ([saved, "--save-rollout", str(tmp_path / "again.npz")], "is a saved rollout already"),
        ([saved, "--best", "--final-frame", png], "--best chooses the policy of a new rollout"),
        ([saved], "needs --output or --final-frame"),
        ([finger_run, "--save-rollout", saved], "already exists"),
        ([finger_run, "--save-rollout", str(tmp_path / "r.txt")], "must end in .npz"),
        ([finger_run, "--save-rollout", str(tmp_path / "r.npz"), "--final-frame", png], "not two"),
        ([finger_run, "--save-rollout", str(tmp_path / "r.npz"), "--output", str(tmp_path / "v.gif")], "not two"),
        ([finger_run, "--save-rollout", str(tmp_path / "r.npz"), "--width", "64", "--taxels"],
         "--width, --taxels shape(s) a picture"),
        ([str(tmp_path / "none.npz"), "--final-frame", png], "no such file"),
    ]:
        assert message in _one_line_exit(capsys, argv), argv
    (tmp_path / "junk.npz").write_bytes(b"not a zip archive")
    assert "is not a rollout saved by render.py" in _one_line_exit(capsys, [str(tmp_path / "junk.npz"),
                                                                            "--final-frame", png])
    np.savez(tmp_path / "part.npz", qpos=np.zeros((1, 2, 3)))
    assert "missing" in _one_line_exit(capsys, [str(tmp_path / "part.npz"), "--final-frame", png])
    fields = dict(np.load(saved))
    for changes, message in [
        (dict(task=np.array("juggling")), "unknown task 'juggling'"),
        (dict(qpos=np.zeros(3)), "qpos must be [clips >= 1, states >= 1, nq]"),
        (dict(time=np.zeros((clips, states + 1))), "time has shape (2, 6), not [2, 5, ...] as qpos"),
        (dict(valid=np.ones(3, bool)), "valid has shape (3,), not [2]"),
        (dict(iteration=np.array([1, 2])), "its iteration one integer"),
    ]:
        np.savez(tmp_path / "other.npz", **{**fields, **changes})
        assert message in _one_line_exit(capsys, [str(tmp_path / "other.npz"), "--final-frame", png]), changes
    # A clip with no finite state has no frame to hold: refused before anything is drawn.
    mj_model, _ = hand.load_hand(hand.scene_path("finger"))
    shapes = dict(qpos=(mj_model.nq,), mocap_pos=(mj_model.nmocap, 3), mocap_quat=(mj_model.nmocap, 4))
    diverged = {**fields, **{name: np.zeros((clips, states) + shape) for name, shape in shapes.items()}}
    diverged["qpos"][1] = np.nan
    np.savez(tmp_path / "nan.npz", **diverged)
    with pytest.MonkeyPatch.context() as patch:  # the refusal comes before any OpenGL is used
        patch.setattr(render, "select_gl_backend", lambda: "none")
        assert "clip(s) 2 of" in _one_line_exit(capsys, [str(tmp_path / "nan.npz"), "--final-frame", png])
    assert not os.path.exists(png)


class _Recorded(Exception):
    """Stops render.py where it would simulate, with the policy it was about to roll out."""


def test_best_rolls_out_the_best_validation_iterations_policy(finger_run, tmp_path, capsys, monkeypatch):
    """--best renders best/'s policy, not the latest checkpoint's: here checkpoint 2 holds
    a policy with every weight zeroed and best/ checkpoint 1's; a run with no best
    iteration is refused in one line. (The simulation is stopped before it starts: what is
    asked is which policy it would roll out.)"""
    import shutil

    import jax
    import jax.numpy as jnp

    directory = str(tmp_path / "finger")
    shutil.copytree(finger_run, directory)
    out = str(tmp_path / "r.npz")
    assert "has no best iteration" in _one_line_exit(capsys, [directory, "--best", "--save-rollout", out])
    run = experiment.load_run(directory, tasks.get)
    first = run.state.policy.params
    zeroed = run.state.replace(policy=run.state.policy.replace(params=jax.tree.map(jnp.zeros_like, first)))
    checkpoint.save(os.path.join(directory, run_files.CHECKPOINTS), 2, zeroed, run.identity)
    run_files.save_best(directory, 1, 0.5)

    def recorded(env, network, state, conditions, T):
        raise _Recorded(state.policy.params)

    monkeypatch.setattr(render, "record_policy", recorded)
    rolled = {}
    for name, argv in (("best", ["--best"]), ("latest", [])):
        with pytest.raises(_Recorded) as stop:
            render.main([directory, "--save-rollout", out, "--no-progress"] + argv)
        rolled[name] = jax.tree.leaves(stop.value.args[0])
    assert all(np.array_equal(a, b) for a, b in zip(rolled["best"], jax.tree.leaves(first)))
    assert any(np.abs(np.asarray(a)).max() > 0 for a in rolled["best"])
    assert all(not np.asarray(a).any() for a in rolled["latest"])
    assert not os.path.exists(out)


@needs_gl
def test_lit_scene_shows_the_finger_target_as_a_ghost():
    from tasks import finger

    render.select_gl_backend()
    mj_model = render.lit_model(hand.scene_path("finger"))
    assert mj_model.nq == hand.load_hand(hand.scene_path("finger"))[0].nq  # same qpos layout
    qpos = np.tile(mj_model.qpos0, (2, 1))
    qpos[1, hand.hand_qpos_index(mj_model)] = 0.8  # far from the target: ghost and hand apart
    plain, lit = (list(render.render_frames(mj_model, qpos, width=96, height=72, progress=False, target=target))
                  for target in (None, finger.TASK.render.target))
    for frame in plain + lit:
        assert frame[0].mean() > 100 and frame[-1].mean() > 60  # the sky, not black
    rgb = np.asarray(lit[1], int)
    green = (rgb[..., 1] > rgb[..., 0] + 40) & (rgb[..., 1] > rgb[..., 2] + 40)
    assert green.sum() > 50, "no ghost"
    rgb = np.asarray(plain[1], int)
    assert not ((rgb[..., 1] > rgb[..., 0] + 40) & (rgb[..., 1] > rgb[..., 2] + 40)).any()


def test_render_and_evaluate_take_the_compile_cache(monkeypatch, capsys, tmp_path):
    from scripts import evaluate as evaluate_script

    calls = []
    monkeypatch.setattr(experiment, "enable_compile_cache", calls.append)
    # Both turn the cache on before loading the run (here: an empty directory, refused).
    assert "no run record" in _one_line_exit(capsys, [str(tmp_path), "--compile-cache", str(tmp_path / "xla")])
    with pytest.raises(SystemExit):
        evaluate_script.main([str(tmp_path), "--compile-cache", ""])
    assert calls == [str(tmp_path / "xla"), ""]


@needs_gl
def test_run_without_checkpoint_is_a_one_line_error(finger_run, tmp_path, capsys):
    broken = tmp_path / "broken"
    os.makedirs(broken)
    (broken / "run.json").write_text(open(os.path.join(finger_run, "run.json")).read())
    assert "checkpoint" in _one_line_exit(capsys, [str(broken), "--output", str(tmp_path / "x.gif")])
    assert not (tmp_path / "x.gif").exists()


def test_unknown_camera_is_refused():
    mj_model, _ = hand.load_hand(hand.scene_path("finger"))
    assert render.camera_id(mj_model, None) == -1
    with pytest.raises(ValueError, match="no camera named 'side'"):
        render.camera_id(mj_model, "side")
