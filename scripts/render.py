#!/usr/bin/env python
"""Render a trained run's global policy to a video: python scripts/render.py RUN_DIR

Rolls the saved global policy out (mean action, no noise) on --conditions fresh unseen
conditions, records the MJX state at every control step, and renders it offscreen with
MuJoCo on the task's scene: one clip per condition, concatenated, T + 1 frames each (the
initial state, then the state after every action). The scene is lit for pictures (a sky
gradient, key lights, lighter links: ``lit_model``) and the task's goal, where it defines
one (Task.render.target; finger: the target joint angles; cylinder: its red stripe turned by
180 deg), is a translucent green ghost. Writes RUN_DIR/policy.mp4 when
imageio-ffmpeg is installed, else RUN_DIR/policy.gif (imageio + pillow); an existing file
is never replaced unless --overwrite. ``--final-frame PNG`` writes each clip's final
state as a picture instead (thesis Fig. 19). Playback defaults to real time, capped at 50 frames
per second (the finger task's 10 ms control steps then play at half speed).

Offscreen OpenGL: MUJOCO_GL from the environment if set, else EGL, then OSMesa. A
machine without either (a headless GPU host) can still simulate: ``--save-rollout NPZ``
writes the recorded rollout (states, taxels, the clips' metrics) without rendering, and
``python scripts/render.py NPZ --final-frame PNG`` (or ``--output``) renders it on a
machine that has OpenGL (no checkpoint needed, nothing compiled).
Bad input exits 2 with one line; a missing library or OpenGL backend exits 1.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from scripts.cli import (OneLineParser, add_compile_cache_argument, non_negative_int,  # noqa: E402
                         positive_float, positive_int, run_directory, run_task_name, unwritable_reason)

GL_CANDIDATES = ("egl", "osmesa")
GL_HINT = ("install an offscreen OpenGL library: EGL (apt-get install libegl1, with a GPU driver or Mesa) "
           "or OSMesa (apt-get install libosmesa6), or set MUJOCO_GL to a backend that works here")
# A GIF holds each frame's delay as a whole number of hundredths of a second (cs), 16 bits
# of them; browsers and most viewers play a delay of 0 or 1 cs as 10 cs (10 fps), so 2 cs
# (50 fps) is the fastest a GIF plays as written. Pillow writes the delay as int(ms / 10)
# and fails on one over 65535 cs (OverflowError, after the whole render).
GIF_MIN_DELAY_CS, GIF_MAX_DELAY_CS = 2, 65535
GIF_MAX_FPS = 100.0 / GIF_MIN_DELAY_CS
GIF_MIN_FPS = 100.0 / GIF_MAX_DELAY_CS  # 655.35 s a frame
GIF_MIN_FPS_SHOWN = "0.00153"  # GIF_MIN_FPS (0.0015259) rounded up: a rate in the range
# imageio-ffmpeg hands ffmpeg the rate as "-r %.02f": below 0.005 that is 0.00, which ffmpeg
# refuses (and below 0.01 it is off by a third or more); ffmpeg reads a rate as a ratio of
# integers up to 1001000, so a larger one is cut to that.
MP4_MIN_FPS, MP4_MAX_FPS = 0.01, 1e6
MAX_DEFAULT_FPS = GIF_MAX_FPS  # real time unless a GIF could not play it
VIDEO_SUFFIXES = (".mp4", ".gif")
_PROBE = ("import mujoco; m = mujoco.MjModel.from_xml_string('<mujoco/>'); "
          "r = mujoco.Renderer(m, 16, 16); r.render(); r.close()")


class EnvironmentProblem(RuntimeError):
    """Something missing from this machine (a library, an OpenGL backend): exit status 1."""


# --------------------------------------------------------------------------- OpenGL
def _backend_env(backend: str) -> dict:
    env = dict(os.environ, MUJOCO_GL=backend)
    if backend in ("egl", "osmesa"):
        env["PYOPENGL_PLATFORM"] = backend  # what mujoco.egl / mujoco.osmesa would set
    return env


def _probe(backend: str) -> str | None:
    """None if MuJoCo can render offscreen with ``backend`` (tried in a child process, so a
    failing backend cannot leave this one half initialised), else the last error line."""
    try:
        result = subprocess.run([sys.executable, "-c", _PROBE], env=_backend_env(backend),
                                capture_output=True, text=True, timeout=120)
    except (OSError, subprocess.TimeoutExpired) as error:
        return str(error)
    if result.returncode == 0:
        return None
    lines = [line.strip() for line in (result.stderr or "").splitlines() if line.strip()]
    return lines[-1] if lines else f"exit status {result.returncode}"


_selected: str | None = None


def select_gl_backend() -> str:
    """Picks the offscreen backend (MUJOCO_GL if set, else the first of egl, osmesa that
    works), exports MUJOCO_GL / PYOPENGL_PLATFORM for it and, if MuJoCo is already
    imported with another one, switches its GL context class. Raises EnvironmentProblem.

    Call it before ``import mujoco`` where MUJOCO_GL is set: MuJoCo's import itself fails
    on an unknown or broken MUJOCO_GL."""
    global _selected
    if _selected is not None:
        return _selected
    requested = os.environ.get("MUJOCO_GL", "").strip().lower()
    candidates = (requested,) if requested else GL_CANDIDATES
    failures = []
    for backend in candidates:
        reason = _probe(backend)
        if reason is None:
            break
        failures.append(f"{backend}: {reason[:160]}")
    else:
        if requested:
            raise EnvironmentProblem(f"MUJOCO_GL={requested} does not work here ({failures[0].split(': ', 1)[1]}); "
                                     f"{GL_HINT}")
        raise EnvironmentProblem(f"no offscreen OpenGL backend works ({'; '.join(failures)}); {GL_HINT}")
    if not requested:
        os.environ.update({k: v for k, v in _backend_env(backend).items() if k in ("MUJOCO_GL", "PYOPENGL_PLATFORM")})
    if "mujoco" in sys.modules:  # imported earlier (e.g. by a test): it chose its context then
        from mujoco.rendering.classic import gl_context

        if getattr(gl_context, "_MUJOCO_GL", backend) != backend and backend in GL_CANDIDATES:
            import importlib

            os.environ.setdefault("PYOPENGL_PLATFORM", backend)
            gl_context.GLContext = importlib.import_module(f"mujoco.{backend}").GLContext
            gl_context._MUJOCO_GL = backend
    _selected = backend
    return backend


# --------------------------------------------------------------------------- writers
def mp4_available() -> bool:
    try:
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        return False
    return True


def temporary_beside(path: str) -> str:
    """A hidden temporary name in ``path``'s directory, with its suffix: a file is written
    there and then moved onto ``path`` (``move_into_place``), so an interrupted write never
    leaves a truncated file under the final name."""
    directory, name = os.path.split(os.path.abspath(path))
    return os.path.join(directory, f".{name}.{os.getpid()}.partial{os.path.splitext(path)[1].lower()}")


def move_into_place(temporary: str, path: str, overwrite: bool, doing: str) -> str:
    """Moves the finished ``temporary`` onto ``path``; FileExistsError (the temporary file
    removed) where ``path`` appeared while ``doing`` and ``overwrite`` is off."""
    if not overwrite and os.path.exists(path):
        os.remove(temporary)
        raise FileExistsError(f"{path} appeared while {doing}; not overwritten (pass --overwrite)")
    os.replace(temporary, path)
    return path


def fps_problem(suffix: str, fps: float) -> str | None:
    """Why a video of type ``suffix`` (.mp4, .gif) cannot play at ``fps``, or None."""
    if suffix == ".gif" and not GIF_MIN_FPS <= fps <= GIF_MAX_FPS:
        return (f"a .gif plays at {GIF_MIN_FPS_SHOWN} to {GIF_MAX_FPS:g} fps, got {fps:g} (a frame lasts "
                f"{GIF_MIN_DELAY_CS} to {GIF_MAX_DELAY_CS} hundredths of a second; viewers slow shorter ones "
                f"down); write .mp4 for another rate")
    if suffix == ".mp4" and not MP4_MIN_FPS <= fps <= MP4_MAX_FPS:
        return f"an .mp4 is written at {MP4_MIN_FPS:g} to {MP4_MAX_FPS:g} fps (ffmpeg's rate), got {fps:g}"
    return None


def gif_delay_cs(fps: float) -> int:
    """The GIF frame delay, in hundredths of a second, nearest to 1 / fps."""
    return int(round(100.0 / fps))


def written_fps(suffix: str, fps: float) -> float:
    """The rate a video of type ``suffix`` holds when asked for ``fps``: a GIF's nearest whole
    delay, an .mp4's rate to two decimals (as imageio-ffmpeg passes it to ffmpeg)."""
    if suffix == ".gif":
        return 100.0 / gif_delay_cs(fps)
    return float(f"{fps:.2f}")


class VideoWriter:
    """Appends uint8 frames [H, W, 3] to an .mp4 (imageio-ffmpeg) or .gif (pillow) file.

    Writes to a temporary file beside ``path`` and moves it into place on ``close``, so an
    interrupted render never leaves a truncated video under the final name; ``abort``
    removes the temporary file (write_video calls it on any failure). ValueError for a
    rate the file type cannot hold (``fps_problem``)."""

    def __init__(self, path: str, fps: float, overwrite: bool = False):
        self.path, self.fps, self.overwrite = path, float(fps), overwrite
        self.suffix = os.path.splitext(path)[1].lower()
        self.temporary = temporary_beside(path)
        self.frames = 0
        self._writer = None
        if self.suffix in VIDEO_SUFFIXES:
            problem = fps_problem(self.suffix, self.fps)
            if problem:
                raise ValueError(problem)
        if self.suffix == ".mp4":
            if not mp4_available():
                raise EnvironmentProblem("writing .mp4 needs imageio-ffmpeg (pip install imageio-ffmpeg); "
                                         "or write a .gif")
            import imageio.v2 as imageio

            try:
                self._writer = imageio.get_writer(self.temporary, format="FFMPEG", mode="I", fps=self.fps,
                                                  codec="libx264", quality=7, pixelformat="yuv420p")
            except BaseException:
                self.abort()
                raise
        elif self.suffix == ".gif":
            try:
                from PIL import Image  # noqa: F401
            except ImportError as error:
                raise EnvironmentProblem(f"writing .gif needs pillow (pip install pillow): {error}") from None
            # Pillow itself, not imageio's pillow plugin: that one writes at close and, where
            # the write fails, writes again when it is garbage collected, with a traceback.
            self._images, self._previous, self._repeats = [], None, 0
            self._delay_cs = gif_delay_cs(self.fps)
        else:
            raise ValueError(f"unsupported video type {self.suffix!r}; use .mp4 or .gif")

    def append(self, frame) -> None:
        if self.suffix == ".mp4":
            self._writer.append_data(frame)
        else:
            import numpy as np
            from PIL import Image

            frame = np.asarray(frame)
            # Pillow merges identical consecutive frames into one of their summed delay,
            # which must fit a GIF's 16 bits as well (a held clip at a very low rate).
            same = self._previous is not None and np.array_equal(frame, self._previous)
            self._repeats = self._repeats + 1 if same else 1
            if self._repeats * self._delay_cs > GIF_MAX_DELAY_CS:
                raise ValueError(f"{self._repeats} identical frames in a row at {self.fps:g} fps would be one GIF "
                                 f"frame of {self._repeats * self._delay_cs / 100:g} s, longer than a GIF holds "
                                 f"({GIF_MAX_DELAY_CS / 100:g} s); raise --fps or write .mp4")
            self._previous = frame
            self._images.append(Image.fromarray(frame))
        self.frames += 1

    def close(self) -> str:
        """Finishes the file and moves it onto ``path``; on failure the temporary file is
        left for ``abort`` (write_video calls it)."""
        if self.suffix == ".mp4":
            self._writer.close()
        else:
            if not self._images:
                raise ValueError("no frames to write")
            first, *rest = self._images
            try:  # loop=0 repeats forever; the delay in ms, a whole number of cs
                first.save(self.temporary, format="GIF", save_all=True, append_images=rest,
                           duration=self._delay_cs * 10, loop=0)
            except OverflowError:  # a delay over 16 bits that append did not foresee
                raise ValueError(f"a frame at {self.fps:g} fps lasts longer than a GIF holds "
                                 f"({GIF_MAX_DELAY_CS / 100:g} s); raise --fps or write .mp4") from None
            self._images = []
        return move_into_place(self.temporary, self.path, self.overwrite, "rendering")

    def abort(self) -> None:
        """Drops what was written: closes the encoder (best effort) and removes the
        temporary file."""
        if self._writer is not None:
            try:
                self._writer.close()
            except Exception:  # noqa: BLE001 - best effort cleanup of a failed write
                pass
        self._images = []
        if os.path.exists(self.temporary):
            os.remove(self.temporary)


# --------------------------------------------------------------------------- host render
def camera_id(mj_model, name: str | None) -> int:
    """-1 (MuJoCo's default free camera) for None, else the id of the named camera."""
    if name is None:
        return -1
    import mujoco

    cid = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, name)
    if cid < 0:
        names = [mj_model.camera(i).name for i in range(mj_model.ncam)]
        choice = f"choose one of {', '.join(names)}" if names else "the scene has none; leave --camera out"
        raise ValueError(f"no camera named {name!r} in the scene; {choice}")
    return cid


GHOST_RGBA = (0.2, 0.85, 0.35, 0.35)  # the target: translucent green over the real scene
SKY = ((0.92, 0.94, 0.97), (0.55, 0.62, 0.72))  # gradient background, top and bottom
KEY_LIGHTS = ((0.6, 0.4, -0.7), (-0.6, -0.5, -0.6))  # directions of two directional lights
FREE_VIEW = (210.0, -25.0)  # azimuth, elevation (deg) of the default view: all four fingers


def lit_model(path: str):
    """The scene at ``path`` compiled for pictures: a gradient sky instead of black, two
    directional lights besides the scene's own, and dark geoms (the hand's links are 0.2
    grey) lifted by 0.3, so the hand reads against the background. Kinematics and qpos
    layout are the file's. Raises ValueError (one line) for a missing or malformed file."""
    import mujoco

    try:
        spec = mujoco.MjSpec.from_file(str(path))
    except Exception as error:  # mujoco raises ValueError with a multi-line message
        first = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise ValueError(f"cannot load scene {path}: {first}") from None
    spec.add_texture(name="render_sky", type=mujoco.mjtTexture.mjTEXTURE_SKYBOX,
                     builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT, rgb1=list(SKY[0]), rgb2=list(SKY[1]),
                     width=256, height=256)
    for k, direction in enumerate(KEY_LIGHTS):
        spec.worldbody.add_light(name=f"render_key{k}", type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
                                 dir=list(direction), diffuse=[0.5, 0.5, 0.5], specular=[0.2, 0.2, 0.2],
                                 castshadow=False)
    mj_model = spec.compile()
    dark = mj_model.geom_rgba[:, :3].max(axis=1) < 0.3
    mj_model.geom_rgba[dark, :3] += 0.3
    return mj_model


def _add_ghost(mj_model, ghost_data, option, scene, bodies) -> int:
    """Adds the moving geoms of ``ghost_data`` (kinematics done) to ``scene`` as translucent
    GHOST_RGBA copies; geoms of bodies outside ``bodies`` (ids; None: all) are made fully
    transparent. Returns how many geoms it added."""
    import mujoco

    first = scene.ngeom
    mujoco.mjv_addGeoms(mj_model, ghost_data, option, mujoco.MjvPerturb(), mujoco.mjtCatBit.mjCAT_DYNAMIC, scene)
    for i in range(first, scene.ngeom):
        geom = scene.geoms[i]
        keep = bodies is None or (geom.objtype == mujoco.mjtObj.mjOBJ_GEOM
                                  and int(mj_model.geom_bodyid[geom.objid]) in bodies)
        geom.rgba[:] = GHOST_RGBA if keep else (0.0, 0.0, 0.0, 0.0)
    return scene.ngeom - first


TAXEL_MIN_N = 1e-3  # readings below this are not drawn: no contact
TAXEL_FULL_N = 1.0  # a reading of this many newtons (or more) is drawn full red and largest


def taxel_markers(mj_model, data, readings):
    """(position [n, 3], radius [n], rgba [n, 4]) of the taxels that read at least
    TAXEL_MIN_N, each a dot on its fingertip's surface in the taxel's direction, from yellow
    and small (weak) to red and large (TAXEL_FULL_N or more). readings: [n_tips * 23] in the
    order of ``hand.TIP_GEOMS`` present in the model (``hand.read_taxels``); data has had its
    kinematics computed."""
    import numpy as np

    from gpsjax.allegro import hand, tactile

    tips = [mj_model.geom(name).id for name in hand.TIP_GEOMS if _has_geom(mj_model, name)]
    readings = np.asarray(readings, np.float64).reshape(len(tips), tactile.TAXELS_PER_TIP)
    positions, radii, colours = [], [], []
    for tip, forces in zip(tips, readings):
        centre, rotation = data.geom_xpos[tip], data.geom_xmat[tip].reshape(3, 3)
        surface = 1.05 * float(mj_model.geom_size[tip][0])
        for direction, force in zip(tactile.TAXEL_DIRECTIONS, forces):
            if not force >= TAXEL_MIN_N:  # also skips NaN
                continue
            strength = min(force / TAXEL_FULL_N, 1.0)
            positions.append(centre + surface * (rotation @ direction))
            radii.append(0.0015 + 0.002 * strength)
            colours.append((1.0, 0.9 * (1.0 - strength), 0.1, 1.0))
    return np.reshape(positions, (-1, 3)), np.asarray(radii), np.reshape(colours, (-1, 4))


def _has_geom(mj_model, name: str) -> bool:
    import mujoco

    return mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_GEOM, name) >= 0


def _add_markers(scene, positions, radii, colours) -> None:
    """Appends spheres to ``scene`` (as many as it has room for)."""
    import mujoco
    import numpy as np

    for position, radius, rgba in zip(positions, radii, colours):
        if scene.ngeom >= scene.maxgeom:
            return
        mujoco.mjv_initGeom(scene.geoms[scene.ngeom], mujoco.mjtGeom.mjGEOM_SPHERE, np.array([radius, 0.0, 0.0]),
                            np.asarray(position, np.float64), np.eye(3).ravel(), np.asarray(rgba, np.float32))
        scene.ngeom += 1


def render_frames(mj_model, qpos, mocap_pos=None, mocap_quat=None, *, width: int = 640, height: int = 480,
                  camera: str | None = None, progress: bool = True, description: str = "rendering",
                  target=None, taxels=None):
    """Yields uint8 frames [height, width, 3], one per row of qpos [F, nq] (with mocap_pos
    [F, nmocap, 3] and mocap_quat [F, nmocap, 4] for models with mocap bodies): sets MjData,
    runs mj_forward and renders. The offscreen GL backend must be chosen (select_gl_backend).

    ``target``: a task's RenderView.target, (mj_model, qpos) -> (goal qpos, body names or None),
    drawn as a translucent ghost in every frame. ``taxels``: [F, n_tips * 23] readings drawn
    on the fingertips (``taxel_markers``). Without --camera the free camera looks from
    FREE_VIEW (MuJoCo's default view shows the hand edge on)."""
    import mujoco
    import numpy as np
    from tqdm import tqdm

    qpos = np.asarray(qpos, np.float64)
    if qpos.ndim != 2 or qpos.shape[1] != mj_model.nq:
        raise ValueError(f"qpos must be [frames, {mj_model.nq}], got {list(qpos.shape)}")
    cid = camera_id(mj_model, camera)
    view = cid
    if cid < 0:
        view = mujoco.MjvCamera()
        mujoco.mjv_defaultFreeCamera(mj_model, view)
        view.azimuth, view.elevation = FREE_VIEW
    option = mujoco.MjvOption()
    ghost = mujoco.MjData(mj_model) if target is not None else None
    # The offscreen framebuffer is sized from the model's visual settings at context creation.
    mj_model.vis.global_.offwidth = max(int(mj_model.vis.global_.offwidth), width)
    mj_model.vis.global_.offheight = max(int(mj_model.vis.global_.offheight), height)
    # A headlight so that the faces toward the camera are never black (lit_model adds the
    # key lights; with a plain model this alone keeps the hand visible).
    mj_model.vis.headlight.ambient[:] = np.maximum(mj_model.vis.headlight.ambient, 0.3)
    mj_model.vis.headlight.diffuse[:] = np.maximum(mj_model.vis.headlight.diffuse, 0.45)
    data = mujoco.MjData(mj_model)
    try:
        renderer = mujoco.Renderer(mj_model, height, width)
    except Exception as error:  # the GL backend's own exception types vary
        first = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise EnvironmentProblem(f"cannot open an offscreen OpenGL context "
                                 f"(MUJOCO_GL={os.environ.get('MUJOCO_GL', '')!r}): {first}; {GL_HINT}") from None
    try:
        for f in tqdm(range(qpos.shape[0]), desc=description, unit="frame", disable=not progress,
                      dynamic_ncols=True, file=sys.stderr):
            data.qpos[:] = qpos[f]
            if mj_model.nmocap and mocap_pos is not None:
                data.mocap_pos[:] = np.asarray(mocap_pos[f]).reshape(mj_model.nmocap, 3)
            if mj_model.nmocap and mocap_quat is not None:
                data.mocap_quat[:] = np.asarray(mocap_quat[f]).reshape(mj_model.nmocap, 4)
            mujoco.mj_forward(mj_model, data)
            renderer.update_scene(data, camera=view, scene_option=option)
            if ghost is not None:
                goal, names = target(mj_model, np.array(data.qpos))
                ghost.qpos[:] = goal
                ghost.mocap_pos[:], ghost.mocap_quat[:] = data.mocap_pos, data.mocap_quat
                mujoco.mj_kinematics(mj_model, ghost)
                bodies = None if names is None else {mj_model.body(name).id for name in names}
                _add_ghost(mj_model, ghost, option, renderer.scene, bodies)
            if taxels is not None:
                _add_markers(renderer.scene, *taxel_markers(mj_model, data, taxels[f]))
            yield renderer.render()
    finally:
        renderer.close()


def write_video(path: str, frames, fps: float, overwrite: bool = False) -> int:
    """Writes an iterable of frames to path (.mp4 or .gif); returns the frame count. On any
    failure (of a frame, of the encoder, of the move into place) no file is left behind
    but what was at ``path`` before."""
    writer = VideoWriter(path, fps, overwrite)
    try:
        for frame in frames:
            writer.append(frame)
        writer.close()
    except BaseException:
        writer.abort()
        raise
    return writer.frames


# --------------------------------------------------------------------------- rollout
def record_policy(env, network, state, conditions, T: int):
    """Mean-action rollouts of the global policy a GPS ``state`` deploys
    (``gpsjax.iteration.phases.deployed_mean``) on conditions [K, dC] (``gpsjax.core.rollout``,
    the loop GPS evaluates with), keeping the simulator state: a dict of arrays with
    leading axes [K, T + 1] (qpos, mocap_pos, mocap_quat, time, taxels: the initial state, then
    after each action), [K, T] (X, U: state and applied action before each step, for the
    task's metrics; zero where the rollout went non-finite) and [K] (valid)."""
    import jax
    import jax.numpy as jnp

    from gpsjax.core.rollout import rollout_policy

    from gpsjax.iteration.phases import deployed_mean
    from gpsjax.iteration.policy_inputs import inner_state

    def snapshot(sim_state):
        sim_state = inner_state(sim_state)  # the task's own state under any policy inputs
        data = sim_state.data
        return {"qpos": data.qpos, "mocap_pos": data.mocap_pos, "mocap_quat": data.mocap_quat,
                "time": data.time, "taxels": sim_state.readings}

    def recorder(env, state, conditions):
        noise = jnp.zeros((conditions.shape[0], 1, T, env.dU))
        samples, states = rollout_policy(env, conditions, deployed_mean(network, state), noise, record=snapshot)
        first_sample = lambda a: a[:, 0]
        return {**jax.tree.map(first_sample, states), "X": samples.X[:, 0], "U": samples.U[:, 0],
                "valid": samples.valid[:, 0]}

    return jax.device_get(jax.jit(recorder)(env, state, jnp.asarray(conditions)))


def _hold_non_finite(qpos, mocap_pos, mocap_quat):
    """Repeats the last finite frame of each clip over its non-finite ones; returns the
    first bad step per clip (None if it stayed finite)."""
    import numpy as np

    diverged = []
    for k in range(qpos.shape[0]):
        finite = (np.isfinite(qpos[k]).all(-1) & np.isfinite(mocap_pos[k]).all((-2, -1))
                  & np.isfinite(mocap_quat[k]).all((-2, -1)))
        bad = np.flatnonzero(~finite)
        diverged.append(int(bad[0]) if bad.size else None)
        if bad.size:
            last = max(int(bad[0]) - 1, 0)
            for array in (qpos, mocap_pos, mocap_quat):
                array[k, bad[0]:] = array[k, last]
    return diverged


# --------------------------------------------------------------------------- main
def final_frame_paths(path: str, clips: int) -> list[str]:
    """--final-frame's files: the path itself for one clip, else path's stem with -1 ... -clips."""
    if clips == 1:
        return [path]
    stem, suffix = os.path.splitext(path)
    return [f"{stem}-{k}{suffix}" for k in range(1, clips + 1)]


def _refuse_existing(parser: OneLineParser, path: str, overwrite: bool, flag: str) -> None:
    """One line and exit 2 where an output path is a directory, a file without --overwrite,
    or a place that cannot be written (``unwritable_reason``)."""
    if os.path.isdir(path):
        parser.fail(f"{path} is a directory")
    if os.path.exists(path) and not overwrite:
        parser.fail(f"{path} already exists; pass --overwrite to replace it or choose another {flag}")
    reason = unwritable_reason(path)
    if reason:
        parser.fail(f"cannot write {path}: {reason}")


def _environment_fail(parser: OneLineParser, message: str):
    print(f"{parser.prog}: error: {message}", file=sys.stderr)
    sys.exit(1)


ROLLOUT_SUFFIX = ".npz"
# What --save-rollout writes (and a saved rollout must hold): arrays with leading axes
# [K, T + 1] as record_policy returns them, [K] for valid and the clips' metric lines.
ROLLOUT_ARRAYS = ("qpos", "mocap_pos", "mocap_quat", "time", "taxels", "valid", "clip_lines")


def _source(parser: OneLineParser, text: str) -> str:
    """The positional argument: a run directory, or a saved rollout (.npz, an existing file)."""
    if not os.path.isdir(text) and text.lower().endswith(ROLLOUT_SUFFIX):
        if not os.path.isfile(text):
            parser.fail(f"{text} is not a saved rollout (no such file)")
        return text
    try:
        return run_directory(text)
    except argparse.ArgumentTypeError as error:
        parser.fail(str(error))


def _load_rollout(parser: OneLineParser, path: str):
    """(task name, iteration, rollout dict) of a file --save-rollout wrote; one line and exit 2
    for anything else (a missing array, shapes that do not fit together, no finite state)."""
    import numpy as np

    def refuse(why: str):
        parser.fail(f"{path} is not a rollout saved by render.py --save-rollout ({why})")

    try:
        with np.load(path, allow_pickle=False) as saved:
            rollout = {name: saved[name] for name in saved.files}
    except Exception as error:  # not a zip, truncated, pickled objects: not ours
        refuse(type(error).__name__)
    missing = [name for name in ROLLOUT_ARRAYS + ("task", "iteration") if name not in rollout]
    if missing:
        refuse(f"missing {', '.join(missing)}")
    task, iteration = rollout.pop("task"), rollout.pop("iteration")
    if task.shape != () or task.dtype.kind != "U" or iteration.shape != () or iteration.dtype.kind not in "iu":
        refuse("its task must be one name and its iteration one integer")
    qpos = rollout["qpos"]
    if qpos.ndim != 3 or qpos.shape[0] < 1 or qpos.shape[1] < 1:
        refuse(f"qpos must be [clips >= 1, states >= 1, nq], got {qpos.shape}")
    K, S = qpos.shape[:2]
    ranks = {"mocap_pos": (4, 3), "mocap_quat": (4, 4), "time": (2, None), "taxels": (3, None)}
    for name, (rank, last) in ranks.items():
        shape = rollout[name].shape
        if len(shape) != rank or shape[:2] != (K, S) or (last is not None and shape[-1] != last):
            refuse(f"{name} has shape {shape}, not [{K}, {S}, ...] as qpos")
    for name in ("valid", "clip_lines"):
        if rollout[name].shape != (K,):
            refuse(f"{name} has shape {rollout[name].shape}, not [{K}]")
    if any(rollout[name].dtype.kind not in "fiu" for name in ranks) or qpos.dtype.kind not in "fiu":
        refuse("its states must be numbers")
    return str(task), int(iteration), rollout


def _simulate(parser: OneLineParser, args, task):
    """Rolls the run's deployed policy out on the fresh conditions: (iteration, rollout dict
    of ROLLOUT_ARRAYS), the clips' metric lines printed."""
    import numpy as np

    from gpsjax.iteration.phases import policy_network
    from gpsjax.run import checkpoint, experiment, run_config

    try:
        run = experiment.load_run(args.source, task, best=args.best)
    except (run_config.RunError, checkpoint.CheckpointError, ValueError) as error:
        parser.fail(str(error))
    env, T = run.problem.env, int(run.config.T)
    conditions = run.task.fresh_conditions(args.seed, args.conditions)
    iteration = int(run.state.iteration)
    print(f"{task.name} run {args.source} after {iteration} iterations: rolling out the global policy "
          f"(mean action) on {args.conditions} fresh unseen conditions (seed {args.seed}), T={T}", flush=True)
    recorded = record_policy(env, policy_network(run.state.config, env), run.state, conditions, T)
    metrics = run.task.metrics(np.asarray(recorded["X"]), np.asarray(recorded["U"]))
    lines = [(" ".join(f"{name}={float(values[k]):.4g}" for name, values in metrics.items())
              if recorded["valid"][k] else "no metrics: the rollout went non-finite") for k in range(args.conditions)]
    rollout = {name: np.asarray(recorded[name]) for name in ROLLOUT_ARRAYS if name != "clip_lines"}
    rollout["clip_lines"] = np.array(lines)
    return iteration, rollout


def main(argv=None) -> int:
    parser = OneLineParser(description=__doc__.splitlines()[0])
    parser.add_argument("source", metavar="RUN_DIR|NPZ",
                        help="a run directory, or a rollout (.npz) that --save-rollout wrote")
    parser.add_argument("--conditions", type=positive_int, help="fresh unseen conditions (clips; default 4)")
    parser.add_argument("--seed", type=non_negative_int, help="seed of the fresh conditions (default 0)")
    parser.add_argument("--best", action="store_true",
                        help="the best validation iteration's policy (best/) instead of the last checkpoint's")
    parser.add_argument("--output", help="video path, .mp4 or .gif (default RUN_DIR/policy.mp4, or .gif "
                                         "without imageio-ffmpeg)")
    parser.add_argument("--fps", type=positive_float,
                        help=f"frames per second (default: real time, at most 50); a .gif holds "
                             f"{GIF_MIN_FPS_SHOWN} to {GIF_MAX_FPS:g}, rounded to whole hundredths of a second a frame")
    parser.add_argument("--width", type=positive_int, help="picture width (default 640)")
    parser.add_argument("--height", type=positive_int, help="picture height (default 480)")
    parser.add_argument("--camera", help="a named camera of the scene (default: MuJoCo's free camera)")
    parser.add_argument("--taxels", action=argparse.BooleanOptionalAction, default=None,
                        help="draw the taxel readings on the fingertips (default: for tasks whose policy "
                             "feels them, Task.render.taxels)")
    parser.add_argument("--final-frame", metavar="PNG",
                        help="instead of a video, each clip's final state as a PNG (thesis Fig. 19): PNG for one "
                             "clip, PNG's name with -1, -2, ... before .png for several")
    parser.add_argument("--save-rollout", metavar="NPZ",
                        help="simulate and write the recorded rollout to NPZ instead of rendering: needs no "
                             "OpenGL; render it elsewhere with render.py NPZ")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing output file")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_compile_cache_argument(parser)
    args = parser.parse_args(argv)
    args.source = _source(parser, args.source)
    saved = args.source.lower().endswith(ROLLOUT_SUFFIX)
    if saved:
        if args.save_rollout is not None:
            parser.fail(f"{args.source} is a saved rollout already: --save-rollout takes a run directory")
        for flag, value in (("--conditions", args.conditions), ("--seed", args.seed)):
            if value is not None:
                parser.fail(f"{flag} chooses the conditions of a new rollout; {args.source} holds its own")
        if args.best:
            parser.fail(f"--best chooses the policy of a new rollout; {args.source} holds its own")
    if args.save_rollout is not None:  # what only a picture uses would be ignored
        given = [flag for flag, value in (("--fps", args.fps), ("--width", args.width), ("--height", args.height),
                                          ("--camera", args.camera), ("--taxels", args.taxels)) if value is not None]
        if given:
            parser.fail(f"{', '.join(given)} shape(s) a picture; --save-rollout draws none (pass them when "
                        f"rendering the saved file)")
    args.width = 640 if args.width is None else args.width
    args.height = 480 if args.height is None else args.height
    args.conditions = 4 if args.conditions is None else args.conditions
    args.seed = 0 if args.seed is None else args.seed
    clips = None if saved else args.conditions  # a saved rollout's clip count is read from it below

    if args.width > 4096 or args.height > 4096:
        parser.fail(f"--width and --height must be at most 4096, got {args.width}x{args.height}")
    output = None
    if args.save_rollout is not None:
        if args.output is not None or args.final_frame is not None:
            parser.fail("--save-rollout writes the rollout instead of pictures: pass it, --output or "
                        "--final-frame, not two")
        if not args.save_rollout.lower().endswith(ROLLOUT_SUFFIX):
            parser.fail(f"--save-rollout {args.save_rollout!r} must end in {ROLLOUT_SUFFIX}")
        _refuse_existing(parser, args.save_rollout, args.overwrite, "--save-rollout")
    elif args.final_frame is not None:
        if args.output is not None:
            parser.fail("--final-frame writes PNGs instead of the video: pass it or --output, not both")
        if os.path.splitext(args.final_frame)[1].lower() != ".png":
            parser.fail(f"--final-frame {args.final_frame!r} must end in .png")
        reason = unwritable_reason(args.final_frame)  # each clip's file is checked once their count is known
        if reason:
            parser.fail(f"cannot write {args.final_frame}: {reason}")
    else:
        if args.output is None:
            if saved:
                parser.fail("a saved rollout needs --output or --final-frame (it has no run directory to write to)")
            output = os.path.join(args.source, "policy.mp4" if mp4_available() else "policy.gif")
        else:
            output = args.output
            if os.path.splitext(output)[1].lower() not in VIDEO_SUFFIXES:
                parser.fail(f"--output {output!r} must end in .mp4 or .gif")
        _refuse_existing(parser, output, args.overwrite, "--output")  # also a missing or read-only directory
        problem = None if args.fps is None else fps_problem(os.path.splitext(output)[1].lower(), args.fps)
        if problem:
            parser.fail(f"--fps {args.fps:g}: {problem}")
        if os.path.splitext(output)[1].lower() == ".mp4" and not mp4_available():
            _environment_fail(parser, "writing .mp4 needs imageio-ffmpeg (pip install imageio-ffmpeg); "
                                      "or pass --output with a .gif name")

    def check_final_frames(clips: int) -> None:
        for path in final_frame_paths(args.final_frame, clips):
            _refuse_existing(parser, path, args.overwrite, "--final-frame")

    if args.final_frame is not None and clips is not None:
        check_final_frames(clips)

    rendering = args.save_rollout is None
    # MuJoCo's import fails outright on a bad MUJOCO_GL: check a requested backend first.
    # Otherwise the probe waits until the task is known to have a scene.
    if rendering and os.environ.get("MUJOCO_GL", "").strip() and "mujoco" not in sys.modules:
        try:
            select_gl_backend()
        except EnvironmentProblem as error:
            _environment_fail(parser, str(error))
    if not rendering and "mujoco" not in sys.modules:
        # Saving draws nothing, so no OpenGL is loaded: a MUJOCO_GL that names no backend working
        # here (as on a GPU host without EGL) must not fail MuJoCo's import. Put back after it.
        requested_gl = os.environ.pop("MUJOCO_GL", None)
        import mujoco  # noqa: F401
        if requested_gl is not None:
            os.environ["MUJOCO_GL"] = requested_gl

    import tasks
    from gpsjax.run import checkpoint, experiment  # heavy imports after the cheap checks
    from gpsjax.run import run_files, run_config

    if saved:
        name, iteration, rollout = _load_rollout(parser, args.source)
        try:
            task = run_config.resolve_task(name, tasks.get, args.source)
        except run_config.RunError as error:
            parser.fail(str(error))
        clips = rollout["qpos"].shape[0]
        if args.final_frame is not None:
            check_final_frames(clips)
    else:
        try:
            experiment.enable_compile_cache(args.compile_cache)
        except run_config.RunError as error:
            parser.fail(str(error))
        # The task first, from the record alone: a task without a scene fails before the
        # (possibly slow) rebuild of its run.
        try:
            task = run_config.resolve_task(run_task_name(args.source), tasks.get,
                                           os.path.join(args.source, run_files.RUN_RECORD))
        except (run_config.RunError, checkpoint.CheckpointError) as error:
            parser.fail(str(error))
    if task.render is None:
        parser.fail(f"task {task.name!r} has no MuJoCo scene to render (Task.render is None)")

    backend = None
    if rendering:
        try:
            backend = select_gl_backend()
        except EnvironmentProblem as error:
            _environment_fail(parser, str(error))

    import numpy as np

    from gpsjax.allegro import hand, tactile

    try:
        mj_model = lit_model(task.render.scene)
        camera_id(mj_model, args.camera)
    except ValueError as error:
        parser.fail(str(error))
    if not saved:
        iteration, rollout = _simulate(parser, args, task)
    else:
        print(f"{task.name} rollout {args.source} (a policy after {iteration} iterations): {clips} clip(s)", flush=True)
    qpos = np.array(rollout["qpos"], np.float64)
    mocap_pos = np.array(rollout["mocap_pos"], np.float64)
    mocap_quat = np.array(rollout["mocap_quat"], np.float64)
    if qpos.shape[-1] != mj_model.nq or mocap_pos.shape[-2] != mj_model.nmocap:
        parser.fail(f"scene {os.path.basename(task.render.scene)} (nq={mj_model.nq}, nmocap={mj_model.nmocap}) does not match "
                    f"the task's simulator (nq={qpos.shape[-1]}, nmocap={mocap_pos.shape[-2]})")
    if args.save_rollout is not None:
        for k, line in enumerate(rollout["clip_lines"]):
            print(f"clip {k + 1}: {line}", flush=True)
        temporary = temporary_beside(args.save_rollout)
        try:
            with open(temporary, "wb") as handle:
                np.savez_compressed(handle, task=np.array(task.name), iteration=np.array(iteration), **rollout)
            move_into_place(temporary, args.save_rollout, args.overwrite, "simulating")
        except FileExistsError as error:
            parser.fail(str(error))
        finally:
            if os.path.exists(temporary):
                os.remove(temporary)
        print(f"wrote {args.save_rollout}: {clips} clip(s) x {qpos.shape[1]} states of the {task.name} policy after "
              f"{iteration} iterations; render it with: python scripts/render.py {args.save_rollout} --final-frame PNG")
        return 0
    T = qpos.shape[1] - 1
    diverged = _hold_non_finite(qpos, mocap_pos, mocap_quat)
    unseen = [k + 1 for k, step in enumerate(diverged) if step == 0]
    if unseen:  # no finite frame to hold (only a saved file can start so)
        parser.fail(f"clip(s) {', '.join(map(str, unseen))} of {args.source} have no finite state to draw")

    times = np.asarray(rollout["time"], np.float64)
    dt = float(times[0, 1] - times[0, 0]) if T >= 1 else 0.0
    real_fps = 1.0 / dt if dt > 0 else MAX_DEFAULT_FPS
    fps = args.fps or min(real_fps, MAX_DEFAULT_FPS)
    if output is not None:
        problem = fps_problem(os.path.splitext(output)[1].lower(), fps)
        if problem:  # the default from a saved rollout's own times (an explicit --fps was checked above)
            parser.fail(f"the clips' real-time rate {fps:g} fps does not fit: {problem}; pass --fps")
    for k in range(clips):
        note = f" (non-finite from step {diverged[k]}: last finite frame held)" if diverged[k] is not None else ""
        print(f"clip {k + 1}: {rollout['clip_lines'][k]}{note}", flush=True)

    count = qpos.shape[0] * qpos.shape[1]
    draw_taxels = task.render.taxels if args.taxels is None else args.taxels
    taxels = None
    if draw_taxels:
        taxels = np.array(rollout["taxels"], np.float64)
        taxels = taxels.reshape(count, taxels.shape[-1])
        tips = sum(_has_geom(mj_model, name) for name in hand.TIP_GEOMS)
        if taxels.shape[-1] != tips * tactile.TAXELS_PER_TIP:
            parser.fail(f"--taxels: the task's simulator reads {taxels.shape[-1]} taxels, the scene "
                        f"{os.path.basename(task.render.scene)} has {tips} fingertips")
        for k, step in enumerate(diverged):  # frames held at the last finite state: its taxels too
            if step is not None:
                held = k * (T + 1) + max(step - 1, 0)
                taxels[k * (T + 1) + step:(k + 1) * (T + 1)] = taxels[held]
    qpos, mocap_pos = qpos.reshape(count, mj_model.nq), mocap_pos.reshape(count, mj_model.nmocap, 3)
    mocap_quat = mocap_quat.reshape(count, mj_model.nmocap, 4)
    if args.final_frame is not None:  # only the state after each clip's last action
        last = np.arange(clips) * (T + 1) + T
        qpos, mocap_pos, mocap_quat = qpos[last], mocap_pos[last], mocap_quat[last]
        taxels = None if taxels is None else taxels[last]
    if output is not None:
        written = written_fps(os.path.splitext(output)[1].lower(), fps)
        if abs(written - fps) > 1e-9 * fps:
            why = ("a GIF's frame delays are whole hundredths of a second" if output.lower().endswith(".gif")
                   else "imageio-ffmpeg passes ffmpeg the rate to two decimals")
            print(f"note: {fps:g} fps is written as {written:.4g} fps ({why})", flush=True)
    frames = render_frames(mj_model, qpos, mocap_pos, mocap_quat,
                           width=args.width, height=args.height, camera=args.camera,
                           progress=not args.no_progress, target=task.render.target, taxels=taxels)
    ghost = "; the target is the green ghost" if task.render.target is not None else ""
    if args.final_frame is not None:
        import imageio.v3 as iio

        paths = final_frame_paths(args.final_frame, clips)
        # frames first: zip then runs the generator to its end, which closes its progress
        # bar at n/n (with paths first it stopped one frame short of it).
        for frame, path in zip(frames, paths):
            iio.imwrite(path, frame)
        print(f"wrote {', '.join(paths)}: the final state of {clips} clip(s) after {T} steps, "
              f"{args.width}x{args.height}, OpenGL {backend}{ghost}")
        return 0
    try:
        count = write_video(output, frames, fps, args.overwrite)
    except EnvironmentProblem as error:
        _environment_fail(parser, str(error))
    except (FileExistsError, ValueError) as error:
        parser.fail(str(error))
    except OSError as error:  # a full disk, a directory gone meanwhile: no partial file is left
        _environment_fail(parser, f"writing {output} failed: {error}")
    if taxels is not None:
        ghost += (f"; taxels reading >= {TAXEL_MIN_N:g} N are dots on the fingertips, yellow to red at "
                  f"{TAXEL_FULL_N:g} N")
    print(f"wrote {output}: {clips} clips x {T + 1} frames = {count} frames, {args.width}x{args.height}, "
          f"{written:.4g} fps ({written / real_fps:.2g}x real time), OpenGL {backend}{ghost}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
