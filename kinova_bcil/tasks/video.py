"""A video of a simulated run: the slave arm, mop and desk rendered offscreen by MuJoCo, with the pad force and the
stroke phase drawn on each frame.

`VideoRecorder` is a listener: every 1/fps s of loop time it copies the simulated slave's joint positions into a
private MjData, renders that, and hands the frame to an encoder thread. The simulation's own MjData is only read,
so a run with a video ends in the same state as one without. It renders inside the loop's thread, which is why the
commands offer --video in lock-step runs only (a frame costs a few ms, the period is 1 ms).

Offscreen OpenGL comes from EGL or OSMesa (MuJoCo's own bindings; MUJOCO_GL=egl or osmesa picks one, else EGL is
tried first). MP4 is encoded by the ffmpeg that the imageio-ffmpeg wheel ships (the optional extra `video`); GIF,
for reports, by Pillow.
"""

from __future__ import annotations

import contextlib
import importlib
import importlib.util
import os
import queue
import sys
import tempfile
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import numpy.typing as npt

from kinova_bcil.drivers.sim.arm import SimArm
from kinova_bcil.errors import BcilError, first_line
from kinova_bcil.fileio import check_writable
from kinova_bcil.tasks.operator import OperatorConfig, script_phase
from kinova_bcil.types import CycleSample

U8 = npt.NDArray[np.uint8]
FORCE_FULL_SCALE = 30.0  # N: the force bar's length at full width
GL_BACKENDS = ("egl", "osmesa")
# the desk's near corner in front, the arm's base at the back: the strokes run across the frame (m, deg)
CAMERA: dict[str, Any] = {"lookat": (0.32, -0.05, 0.1), "distance": 2.0, "azimuth": 215.0, "elevation": -22.0}
GL_PACKAGES = {"egl": "libegl1 (EGL)", "osmesa": "libosmesa6 (OSMesa)"}


class VideoError(BcilError):
    """A video cannot be rendered or written."""


def gl_context(width: int, height: int) -> tuple[str, Any]:
    """An offscreen OpenGL context made current in this thread, and the backend's name.

    :raises VideoError: when neither EGL nor OSMesa works here; the message names the system packages.
    """
    wanted = os.environ.get("MUJOCO_GL", "").lower().strip()
    order = (wanted,) if wanted in GL_BACKENDS else GL_BACKENDS
    tried = []
    # a backend whose library is missing fails inside GLContext.__init__, and that half-built object's __del__
    # then raises too: Python would print it as an "Exception ignored" traceback, so such reports are muted here
    hook, sys.unraisablehook = sys.unraisablehook, lambda _u: None
    try:
        for name in order:
            try:
                ctx = importlib.import_module(f"mujoco.{name}").GLContext(width, height)
                ctx.make_current()
                return name, ctx
            except Exception as e:  # each backend fails in its own way (ImportError, OSError, GLError, ...)
                tried.append(f"{name}: {first_line(e)[:100]}")
    finally:
        sys.unraisablehook = hook
    need = " or ".join(GL_PACKAGES[n] for n in order)
    apt = " ".join(GL_PACKAGES[n].split()[0] for n in order)
    raise VideoError(f"no offscreen OpenGL for the video ({'; '.join(tried)}): install {need}, "
                     f"e.g. apt-get install {apt}")


def gl_available() -> str | None:
    """The offscreen OpenGL backend that works on this machine, or None (checked in a throwaway thread)."""
    found: list[str] = []

    def probe() -> None:
        with contextlib.suppress(VideoError):
            name, ctx = gl_context(16, 16)
            ctx.free()
            found.append(name)

    t = threading.Thread(target=probe, daemon=True)
    t.start()
    t.join(30)
    return found[0] if found else None


class SceneRenderer:
    """Renders a MuJoCo model's scene from a fixed camera into RGB arrays, with text and a force bar on top."""

    def __init__(self, model: mujoco.MjModel, width: int = 640, height: int = 480) -> None:
        vis = model.vis.global_
        if width > vis.offwidth or height > vis.offheight:
            raise VideoError(f"video size {width}x{height} is above the model's offscreen buffer "
                             f"{vis.offwidth}x{vis.offheight}")
        self.model = model
        self.width, self.height = width, height
        self.backend, self._gl = gl_context(width, height)
        self._con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._con)
        self._scene = mujoco.MjvScene(model, maxgeom=2000)
        self._opt = mujoco.MjvOption()
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        self._cam.lookat[:] = CAMERA["lookat"]
        self._cam.distance = CAMERA["distance"]
        self._cam.azimuth = CAMERA["azimuth"]
        self._cam.elevation = CAMERA["elevation"]
        # the model has no light of its own: a brighter headlight (visual only; mj_step never reads model.vis)
        model.vis.headlight.ambient[:] = (0.35, 0.35, 0.35)
        model.vis.headlight.diffuse[:] = (0.75, 0.75, 0.75)
        self._rect = mujoco.MjrRect(0, 0, width, height)
        self._rgb = np.zeros((height, width, 3), dtype=np.uint8)

    def render(self, data: mujoco.MjData, labels: str = "", values: str = "", force: float | None = None) -> U8:
        """One frame of `data`'s scene (H, W, 3) uint8, top row first; `labels`/`values` are newline-separated
        lines drawn at the top left, `force` (N) a bar along the bottom edge."""
        self._gl.make_current()
        mujoco.mjv_updateScene(self.model, data, self._opt, None, self._cam, mujoco.mjtCatBit.mjCAT_ALL,
                               self._scene)
        mujoco.mjr_render(self._rect, self._scene, self._con)
        if labels:
            mujoco.mjr_overlay(mujoco.mjtFont.mjFONT_NORMAL, mujoco.mjtGridPos.mjGRID_TOPLEFT, self._rect, labels,
                               values, self._con)
        if force is not None and np.isfinite(force):
            w = int(self.width * min(max(force, 0.0), FORCE_FULL_SCALE) / FORCE_FULL_SCALE)
            if w > 0:
                mujoco.mjr_rectangle(mujoco.MjrRect(0, 0, w, 10), 0.9, 0.35, 0.1, 1.0)
        mujoco.mjr_readPixels(self._rgb, None, self._rect, self._con)
        return np.flipud(self._rgb).copy()

    def close(self) -> None:
        self._con.free()
        self._gl.free()


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def check_target(path: Path) -> Path:
    """The folder a video goes to, after checking the suffix (.mp4 or .gif), the folder and the MP4 encoder.

    :raises VideoError: one line saying what to change.
    """
    suffix = path.suffix.lower()
    if suffix not in (".mp4", ".gif"):
        raise VideoError(f"{path}: give a .mp4 or .gif file for the video")
    parent = path.parent if str(path.parent) else Path(".")
    try:
        check_writable(path)
    except OSError as e:
        raise VideoError(str(e)) from None
    if suffix == ".mp4" and importlib.util.find_spec("imageio_ffmpeg") is None:
        raise VideoError("an MP4 video needs imageio-ffmpeg: pip install 'kinova-bcil[video]' (or write a .gif)")
    return parent


class FrameWriter:
    """Writes frames to an MP4 (ffmpeg from imageio-ffmpeg) or a GIF (Pillow) on a thread of its own, into a
    temporary file renamed onto the target by `close()`; `abort()` removes it."""

    def __init__(self, path: Path, fps: float, size: tuple[int, int]) -> None:
        self.path = Path(path)
        self.fps = fps
        self.size = size  # (width, height)
        parent = check_target(self.path)
        suffix = self.path.suffix.lower()
        if suffix == ".mp4":
            import imageio_ffmpeg

            self._ffmpeg: Any = imageio_ffmpeg
        fd, tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=f".tmp{suffix}", dir=parent)
        os.close(fd)
        self._tmp = Path(tmp)
        self.frames = 0
        self._q: queue.Queue[U8 | None] = queue.Queue(maxsize=32)
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="video-writer", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            if self.path.suffix.lower() == ".gif":
                self._write_gif()
            else:
                self._write_mp4()
        except BaseException as e:  # reported by close()
            self._error = e
            while self._q.get() is not None:  # keep draining so put() never blocks on a dead writer
                pass

    def _write_mp4(self) -> None:
        gen = self._ffmpeg.write_frames(os.fspath(self._tmp), self.size, fps=self.fps, codec="libx264",
                                        pix_fmt_out="yuv420p", quality=7, macro_block_size=16,
                                        ffmpeg_log_level="error")
        gen.send(None)
        try:
            while (frame := self._q.get()) is not None:
                gen.send(frame)
        finally:
            gen.close()

    def _write_gif(self) -> None:
        from PIL import Image

        frames = []
        while (frame := self._q.get()) is not None:
            frames.append(Image.fromarray(frame).quantize(colors=128, method=Image.Quantize.MEDIANCUT))
        if frames:
            frames[0].save(self._tmp, format="GIF", save_all=True, append_images=frames[1:], loop=0,
                           duration=round(1000 / self.fps), optimize=True)

    def put(self, frame: U8) -> None:
        self._q.put(frame)
        self.frames += 1

    def close(self) -> Path:
        """Finish the file and rename it onto the target. Raises VideoError when encoding failed."""
        self._q.put(None)
        self._thread.join()
        if self._error is not None or self.frames == 0:
            self.abort()
            why = f"{type(self._error).__name__}: {self._error}" if self._error else "no frame was rendered"
            raise VideoError(f"{self.path}: video not written ({why})")
        os.chmod(self._tmp, 0o666 & ~_umask())  # mkstemp's 0600 is for the half-written file only
        os.replace(self._tmp, self.path)
        return self.path

    def abort(self) -> None:
        if self._thread.is_alive():
            self._q.put(None)
            self._thread.join()
        with contextlib.suppress(OSError):
            self._tmp.unlink()


PhaseFn = Callable[[float], str]


def phase_text(cfg: OperatorConfig | None = None) -> PhaseFn:
    """The stroke phase at loop time t as the video shows it: the operator's script (a play run is timed alike)."""
    c = cfg or OperatorConfig()

    def text(t: float) -> str:
        p = script_phase(c, t)
        return f"stroke {p.stroke + 1}/{c.n_strokes}" if p.name == "stroke" else p.name

    return text


def window_phase(window: tuple[float, float]) -> PhaseFn:
    """The phase of a play run, which follows no script: before, in and after the stroke window (s)."""
    return lambda t: "reach" if t < window[0] else ("strokes" if t < window[1] else "hold")


class VideoRecorder:
    """A listener that renders the simulated slave every 1/fps s of loop time into `path` (.mp4 or .gif).

    :param arm: the simulated slave (the mopping world's `slave`); `bind` moves the recorder to another one.
    :param path: the video file; written beside itself and renamed by `close()`.
    :param fps: frames per second of loop time (1/s).
    :param size: (width, height) in pixels.
    :param phase: t (s) -> the stroke phase's text; default: the operator's script.
    :param title: the first line drawn on every frame.
    :param window: (start, end) s of loop time to render; default: the whole run.
    """

    def __init__(self, arm: SimArm, path: Path, fps: float = 30.0, size: tuple[int, int] = (640, 480),
                 phase: PhaseFn | None = None, title: str = "", window: tuple[float, float] | None = None) -> None:
        self.path = Path(path)
        self.fps = fps
        self.phase = phase or phase_text()
        self.title = title
        self.window = window
        self._writer = FrameWriter(self.path, fps, size)
        try:
            self._renderer = SceneRenderer(arm.model, *size)
        except BaseException:
            self._writer.abort()
            raise
        self.bind(arm)

    def bind(self, arm: SimArm, title: str | None = None, phase: PhaseFn | None = None) -> None:
        """Render `arm` from now on (a new episode's world); its frames follow the earlier ones."""
        if arm.model is not getattr(self, "_model", None):
            if hasattr(self, "_model"):
                self._renderer.close()
                self._renderer = SceneRenderer(arm.model, self._renderer.width, self._renderer.height)
            self._model = arm.model
            self._data = mujoco.MjData(arm.model)
        self.arm = arm
        if title is not None:
            self.title = title
        if phase is not None:
            self.phase = phase
        self._next = self.window[0] if self.window else 0.0

    def __call__(self, s: CycleSample) -> None:
        if s.t + 1e-9 < self._next or (self.window and s.t > self.window[1]):
            return
        self._next += 1.0 / self.fps
        src, d = self.arm.data, self._data
        d.qpos[:] = src.qpos
        d.qvel[:] = src.qvel
        mujoco.mj_forward(self._model, d)
        force = s.extras.get("pad_force", float("nan"))
        labels = "\n".join(x for x in (self.title and "run", "time", "pad force", "phase") if x)
        values = "\n".join(x for x in (self.title, f"{s.t:6.2f} s", f"{force:5.1f} N",
                                       self.phase(s.t)) if x)
        self._writer.put(self._renderer.render(d, labels, values, force))

    @property
    def frames(self) -> int:
        return self._writer.frames

    def close(self) -> Path:
        """Finish the video; returns its path. Raises VideoError when nothing could be written."""
        self._renderer.close()
        return self._writer.close()

    def abort(self) -> None:
        self._renderer.close()
        self._writer.abort()


class VideoSpec:
    """What a command asked for: the file, frame rate and size, the loop-time window to film (None: all) and a
    title; `recorder(arm)` starts the recording."""

    def __init__(self, path: Path | str, fps: float = 30.0, size: tuple[int, int] = (640, 480),
                 window: tuple[float, float] | None = None, title: str | None = None) -> None:
        self.path = Path(path)
        self.fps = fps
        self.size = size
        self.window = window
        self.title = title  # overrides the run's own title

    def recorder(self, arm: SimArm, phase: PhaseFn | None = None, title: str = "") -> VideoRecorder:
        return VideoRecorder(arm, self.path, self.fps, self.size, phase, self.title or title, self.window)


def checked_spec(path: Path | str | None, realtime: bool, simulated: bool) -> VideoSpec | None:
    """The VideoSpec a command's --video asks for, checked before anything runs or is written (None: no video).

    :raises VideoError: one line: not the simulator, --realtime, a bad suffix or folder, no MP4 encoder, or no
        offscreen OpenGL here.
    """
    if path is None:
        return None
    p = Path(path)
    if not simulated:
        raise VideoError("--video renders the simulated world: it needs kinova-sim arms")
    if realtime:
        raise VideoError("--video renders in the loop's thread, so only in lock-step runs: drop --realtime")
    check_target(p)
    if gl_available() is None:
        gl_context(16, 16)  # raises the one line that names the missing system package
    return VideoSpec(p)


@contextlib.contextmanager
def recording_video(spec: VideoSpec | None, arm: SimArm | None, phase: PhaseFn | None = None,
                    title: str = "", realtime: bool = False) -> Iterator[VideoRecorder | None]:
    """A VideoRecorder for the body's run (None without a spec); the video is finished however the run ends, so
    a run stopped by a fault or Ctrl-C still leaves a playable video of what happened up to then."""
    if spec is None:
        yield None
        return
    if arm is None:
        raise VideoError("--video renders the simulated world: it needs kinova-sim arms")
    if realtime:
        raise VideoError("--video renders in the loop's thread, so only in lock-step runs: drop --realtime")
    rec = spec.recorder(arm, phase, title)
    try:
        yield rec
    except BaseException:
        with contextlib.suppress(VideoError):
            rec.close()
        raise
    rec.close()
