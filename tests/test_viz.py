"""Video of a simulated run and the live view: rendering leaves the simulation's results alone, the frames show the
mop move, the files open in third-party readers (ffmpeg, Pillow, rerun), and every refusal is one line."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from kinova_bcil.cli.main import cli
from kinova_bcil.cli.teleop_cmd import setup_from
from kinova_bcil.config import default_arm
from kinova_bcil.recording import RecordingFile
from kinova_bcil.tasks.experiment import play_run
from kinova_bcil.tasks.video import VideoSpec, gl_available
from kinova_bcil.types import ArmSample, ArmState, CycleSample

DT = 1e-3
needs_gl = pytest.mark.skipif(gl_available() is None, reason="no offscreen OpenGL (EGL or OSMesa) on this machine")


def _sweep(n: int, amp: float = 0.25) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A master response that turns the base joint by `amp` rad over n samples (and back): the mop sweeps."""
    t = np.arange(n) * DT
    th = np.tile(np.asarray(default_arm().home), (n, 1))
    th[:, 0] += amp * np.sin(np.pi * t / t[-1])
    dth = np.gradient(th, DT, axis=0)
    return th, dth, np.zeros_like(th)


def _replay_file(path: Path, n: int) -> Path:
    th, dth, tau = _sweep(n)
    with RecordingFile(path, writer="thread") as rf:
        rec = rf.begin_episode({"control_period": DT, "mop_length": 0.5})
        for k in range(n):
            a = ArmSample(ArmState(th[k], dth[k], tau[k], tau[k], k * DT), np.zeros(6), np.zeros(6))
            rec(CycleSample(k, k * DT, a, a, {}))
        rec.end()
    return path


def _pad_centroid(frame: np.ndarray) -> np.ndarray:
    """Pixel centroid of the blue pad (the only strongly blue thing in the scene)."""
    f = frame.astype(int)
    mask = (f[..., 2] > 120) & (f[..., 2] > f[..., 0] + 60) & (f[..., 2] > f[..., 1] + 20)
    assert mask.sum() > 20, "the pad is not in the frame"
    ys, xs = np.nonzero(mask)
    return np.array([xs.mean(), ys.mean()])


def _project(p: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Pixel (x, y) of world point p in the video's free camera (SceneRenderer's), by MuJoCo's convention:
    the camera looks along (cos el cos az, cos el sin az, sin el) at lookat from distance, fovy vertical."""
    import mujoco

    from kinova_bcil.drivers.sim.config import SimConfig
    from kinova_bcil.drivers.sim.model import build_model
    from kinova_bcil.tasks import video

    w, h = size
    cam = video.CAMERA
    az, el = np.radians(cam["azimuth"]), np.radians(cam["elevation"])
    f = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    eye = np.asarray(cam["lookat"]) - cam["distance"] * f
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    v = p - eye
    model, _ = build_model(SimConfig(tool="mop"))
    assert isinstance(model, mujoco.MjModel)
    k = (h / 2) / np.tan(np.radians(model.vis.global_.fovy) / 2)
    return np.array([w / 2 + k * (v @ r) / (v @ f), h / 2 - k * (v @ u) / (v @ f)])


@needs_gl
def test_video_leaves_the_run_unchanged_and_shows_the_mop_where_it_is(tmp_path: Path) -> None:
    from PIL import Image, ImageSequence

    setup = setup_from(None, None, None, None)
    replay = _sweep(1200)
    plain = play_run(setup, 0.5, 1.2, replay=replay, blend_in=0.0)
    gif = tmp_path / "run.gif"
    pads: list[np.ndarray] = []
    filmed = play_run(setup, 0.5, 1.2, replay=replay, blend_in=0.0, video=VideoSpec(gif, fps=10, size=(320, 240)),
                      listeners=[lambda s: pads.append(np.array([s.extras[f"pad_{c}"] for c in "xyz"]))])
    for name in ("theta_s", "tau_s", "pad_force", "pad_xy"):
        np.testing.assert_array_equal(getattr(plain.trace, name), getattr(filmed.trace, name), err_msg=name)
    frames = [np.asarray(f.convert("RGB")) for f in ImageSequence.Iterator(Image.open(gif))]
    assert len(frames) == 12 and frames[0].shape == (240, 320, 3)  # 1.2 s at 10 fps
    assert np.linalg.norm(pads[600][:2] - pads[0][:2]) > 0.05  # the sweep moves the pad 5 cm and more
    # frame j is rendered at cycle 100 j: the blue pad is in the picture where the simulator puts it
    for j in range(12):
        np.testing.assert_allclose(_pad_centroid(frames[j]), _project(pads[100 * j], (320, 240)), atol=4.0,
                                   err_msg=f"frame {j}")
    assert np.linalg.norm(_pad_centroid(frames[6]) - _pad_centroid(frames[0])) > 5


@needs_gl
def test_cli_play_video_opens_in_ffmpeg(tmp_path: Path) -> None:
    imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg")
    demo = _replay_file(tmp_path / "demo.h5", 1000)
    out = tmp_path / "run.mp4"
    r = CliRunner().invoke(cli, ["play", "--replay", str(demo), "--duration", "1", "--video", str(out)])
    assert r.exit_code == 0, r.output
    assert f"wrote the video to {out}" in r.output
    reader = imageio_ffmpeg.read_frames(str(out))
    meta = next(reader)
    n = sum(1 for _ in reader)
    assert meta["codec"] == "h264" and meta["fps"] == 30.0 and meta["size"] == (640, 480) and n == 30
    assert not list(tmp_path.glob(".run.mp4.*"))  # the temporary file was renamed


def test_video_refusals_are_one_line(tmp_path: Path) -> None:
    demo = _replay_file(tmp_path / "demo.h5", 200)
    run = CliRunner().invoke
    for extra, words in ((["--video", str(tmp_path / "x.avi")], ".mp4 or .gif"),
                         (["--video", str(tmp_path / "x.gif"), "--realtime"], "lock-step"),
                         (["--video", str(tmp_path / "no" / "x.gif")], "does not exist")):
        r = run(cli, ["play", "--replay", str(demo), "--duration", "0.1", *extra])
        assert r.exit_code != 0, extra
        assert words in r.output and len(r.output.strip().splitlines()) == 1, r.output
    assert not list(tmp_path.rglob("*.gif")) and not list(tmp_path.glob(".x*"))
    # refused before anything is written: no recording file is begun for a video that cannot be made
    r = run(cli, ["record", "--out", str(tmp_path / "r.h5"), "--duration", "0.1", "--video", str(tmp_path / "x.avi")])
    assert r.exit_code != 0 and ".mp4 or .gif" in r.output and not (tmp_path / "r.h5").exists()
    r = run(cli, ["play", "--replay", str(demo), "--duration", "0.1", "--record", str(tmp_path / "p.h5"), "--realtime",
                  "--video", str(tmp_path / "x.gif")])
    assert r.exit_code != 0 and "lock-step" in r.output and not (tmp_path / "p.h5").exists()


def test_no_offscreen_gl_is_one_line(tmp_path: Path) -> None:
    demo = _replay_file(tmp_path / "demo.h5", 200)
    code = ("import sys\nfrom kinova_bcil.cli.main import cli\n"
            f"cli(['play', '--replay', {str(demo)!r}, '--duration', '0.1', '--video', {str(tmp_path / 'x.gif')!r}])")
    env = {**os.environ, "MUJOCO_GL": "osmesa", "PYOPENGL_PLATFORM": "osmesa", "PYTHONPATH": os.getcwd()}
    if gl_available() == "osmesa":
        pytest.skip("OSMesa works here: the refusal cannot be shown")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env)
    assert p.returncode == 1 and "Traceback" not in p.stderr, p.stderr
    line = p.stderr.strip()
    assert line.startswith("Error: no offscreen OpenGL") and "libosmesa6" in line and "\n" not in line


def test_live_view_saves_what_the_loop_saw(tmp_path: Path) -> None:
    pytest.importorskip("rerun")
    from rerun.chunk import RrdReader

    from kinova_bcil.tasks.liveview import LiveView

    rng = np.random.default_rng(3)
    view = LiveView(DT, rate=100, save=tmp_path / "v.rrd")
    sent = {}
    for k in range(1500):
        arms = [ArmSample(ArmState(rng.standard_normal(6), rng.standard_normal(6), rng.standard_normal(6),
                                   np.zeros(6)), np.zeros(6), np.zeros(6)) for _ in range(2)]
        view(CycleSample(k, k * DT, arms[0], arms[1], {"pad_force": 0.01 * k}))
        if k % 10 == 0:
            sent[round(k * DT * 1e6)] = (arms[1].state.theta.copy(), arms[0].state.tau.copy(), 0.01 * k)
    assert view.close() == {"sent": 150, "dropped": 0}
    got: dict[str, dict[int, object]] = {"/slave/theta": {}, "/master/tau": {}, "/slave/pad_force": {}}
    for chunk in RrdReader(tmp_path / "v.rrd").store().stream():
        if chunk.entity_path in got:
            b = chunk.to_record_batch().to_pydict()
            for t, v in zip(b["loop"], b["Scalars:scalars"], strict=True):
                got[chunk.entity_path][round(t.total_seconds() * 1e6)] = v
    assert sorted(got["/slave/theta"]) == sorted(sent)
    for us, (theta_s, tau_m, force) in sent.items():
        np.testing.assert_array_equal(got["/slave/theta"][us], theta_s)
        np.testing.assert_array_equal(got["/master/tau"][us], tau_m)
        assert got["/slave/pad_force"][us] == [force]


def test_cli_teleop_view_save_and_video(tmp_path: Path) -> None:
    pytest.importorskip("rerun")
    rrd = tmp_path / "t.rrd"
    args = ["teleop", "--duration", "0.3", "--quiet", "--view-save", str(rrd)]
    if gl_available() is not None:
        args += ["--video", str(tmp_path / "t.gif")]
    r = CliRunner().invoke(cli, args)
    assert r.exit_code == 0, r.output
    assert "live view: 30 snapshots sent" in r.output
    p = subprocess.run([str(Path(sys.executable).parent / "rerun"), "rrd", "verify", str(rrd)], capture_output=True,
                       text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    if gl_available() is not None:
        assert (tmp_path / "t.gif").stat().st_size > 0


def test_missing_rerun_is_one_clean_line(tmp_path: Path) -> None:
    code = ("import sys; sys.modules['rerun'] = None\nfrom kinova_bcil.cli.main import cli\n"
            f"cli(['teleop', '--duration', '0.1', '--quiet', '--view-save', {str(tmp_path / 'v.rrd')!r}])")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                       env={**os.environ, "PYTHONPATH": os.getcwd()})
    assert p.returncode == 1 and p.stderr.strip() == "Error: the live view needs rerun: pip install 'kinova-bcil[view]'"


def test_view_without_a_display_is_one_line(monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("rerun")
    if not sys.platform.startswith("linux"):
        pytest.skip("the display check is Linux's")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    r = CliRunner().invoke(cli, ["teleop", "--duration", "0.1", "--quiet", "--view"])
    assert r.exit_code == 1 and r.output.strip().splitlines() == [
        "Error: no display for the rerun viewer here (DISPLAY is not set): use --view-save FILE.rrd and open it "
        "with `rerun FILE.rrd` where there is one"]
