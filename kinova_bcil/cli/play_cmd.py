"""`bcil play`: the network takes the master's place; the slave's controller is the one of the demonstrations."""

from __future__ import annotations

import contextlib
import math
from pathlib import Path
from typing import TYPE_CHECKING

import click

from kinova_bcil.cli.common import (
    LONGEST_RUN,
    bcil_errors,
    check_duration,
    check_mop_length,
    check_number,
    check_viz_outputs,
    close_view,
    config_file_options,
    config_inputs,
    field_option,
    is_sim,
    live_view,
    make_transport,
    mop_length_option,
    print_summary,
    realtime_option,
    setup_from,
    stop_arms_on_signals,
    table,
    task_option,
    transport_options,
    viz_options,
)
from kinova_bcil.config import MOP_LENGTH_RANGE
from kinova_bcil.fileio import HDF5, check_output
from kinova_bcil.tasks.rig import Rig
from kinova_bcil.tasks.spec import PROFILES

if TYPE_CHECKING:
    from kinova_bcil.tasks.experiment import PlayReport
    from kinova_bcil.tasks.spec import Reference, TaskSpec


def parse_change(spec: str | None) -> tuple[float, float, float] | None:
    """T:L or T:L:RAMP (s, m, s); the handle extends over RAMP seconds (default 3 s, as a person does it)."""
    if not spec:
        return None
    try:
        parts = [float(x) for x in spec.split(":")]
        if len(parts) not in (2, 3):
            raise ValueError(spec)
        t, length = parts[0], parts[1]
        ramp = parts[2] if len(parts) == 3 else 3.0
    except ValueError:
        raise click.BadParameter(
            f"'{spec}' is not T:L (time s, length m), e.g. 30:0.53", param_hint="--change-length"
        ) from None
    lo, hi = MOP_LENGTH_RANGE
    if not all(math.isfinite(x) for x in parts) or t < 0 or ramp < 0 or not lo <= length <= hi:
        raise click.BadParameter(
            f"'{spec}': T and RAMP must be finite and >= 0 s, L within {lo:g}..{hi:g} m", param_hint="--change-length"
        )
    return t, length, ramp


@click.command("play")
@click.argument("model", required=False, type=click.Path())
@transport_options("slave", default_channel="slave")
@click.option("--replay", "replay_file", type=click.Path(exists=True, dir_okay=False),
              help="motion-copying baseline: replay the master response of an episode of this HDF5 file")
@click.option("--episode", type=click.IntRange(0), default=0, show_default=True, help="episode to replay with --replay")
@mop_length_option
@click.option("--change-length", "change", default=None,
              help="T:L[:RAMP], extend/shorten the mop to L m from t = T s over RAMP s (default 3)")
@click.option("--duration", type=float, default=None,
              help="run length (s)  [default: the task spec's play_duration, 74 s]")
@click.option("--record", "record_file", type=click.Path(dir_okay=False), help="record the run (HDF5, appended)")
@click.option("--backend", type=click.Choice(["fast", "torch", "onnx"]), default="fast", show_default=True,
              help="single-step inference path")
@field_option("--blend-in", model=Rig.play, field="blend_in", type=float,
              help="s over which the slave's target moves from its own response to the prediction")
@realtime_option
@task_option
@config_file_options
@viz_options
@bcil_errors
@stop_arms_on_signals
def play(model: str | None, slave_interface: str, slave_channel: str, slave_bitrate: int, slave_fd: bool,
         replay_file: str | None, episode: int, mop_length: float, change: str | None, duration: float | None,
         record_file: str | None, backend: str, blend_in: float, realtime: bool, task_file: str | None,
         gains_file: str | None, calibration_file: str | None, loop_file: str | None, arm_file: str | None,
         video: Path | None = None, view: bool = False, view_save: Path | None = None) -> None:
    """Autonomous operation: MODEL (a training folder, a checkpoint, or the name of a shipped policy: `demo`,
    the policy of the demo's report) predicts the master's response every network
    period and the slave's bilateral law follows it (eq. 8). With --replay instead, a recorded master response is
    played open loop through the same controller (the motion-copying baseline). The run ends with its verdict
    under the task spec, against the demonstrations the model was trained on (or those of the --replay file)."""
    from kinova_bcil.tasks.experiment import replay_arrays
    from kinova_bcil.tasks.mopping import check_change_time
    from kinova_bcil.tasks.spec import load_task
    from kinova_bcil.tasks.video import checked_spec

    if (model is None) == (replay_file is None):
        raise click.UsageError("give a MODEL to play, or --replay DATA.h5 for the motion-copying baseline")
    shipped_dir = None if model is None else shipped_model(model)
    if shipped_dir is not None:
        model = str(shipped_dir)
    ch = parse_change(change)
    check_mop_length(mop_length)
    check_duration(duration)
    task = load_task(task_file)
    if duration is None:
        duration = task.play_duration
    if ch is not None:
        try:
            check_change_time(ch[0], duration)
        except ValueError as e:
            raise click.BadParameter(f"'{change}': {e}; give a T below --duration", param_hint="--change-length"
                                     ) from None
    check_number(blend_in, "--blend-in", 0.0, LONGEST_RUN, "s")
    setup = setup_from(gains_file, calibration_file, loop_file, arm_file)
    read = None if model is None else Path(model) / "best.pt" if Path(model).is_dir() else model
    inputs = [("the checkpoint it plays", read), ("the --replay file", replay_file),
              *config_inputs(gains_file, calibration_file, loop_file, arm_file)]
    check_viz_outputs(video, view_save, inputs, [("--record", record_file)])
    spec = checked_spec(video, realtime, is_sim(slave_interface))
    if record_file:
        check_output(record_file, HDF5, "--record", inputs)
        if Path(record_file).exists():
            from kinova_bcil.recording.reader import verify_file

            verify_file(record_file)  # before the arm moves: a file that cannot take the run is refused now
    predictor = None
    replay = None
    label = ""
    if model is not None:
        from kinova_bcil.learning.policy import Policy

        # the fast backend splits each step: the recurrent half runs in the cycle after (PlayCycle)
        predictor = Policy.load(model, backend=backend, deferred=backend == "fast")  # type: ignore[arg-type]
        label = f"policy {model}"
    else:
        assert replay_file is not None
        th, dth, tau, rec_len = replay_arrays(replay_file, episode)
        replay = (th, dth, tau)
        label = f"replay {replay_file}#{episode} (recorded at {rec_len:.3f} m)"
    slave = make_transport(slave_interface, slave_channel, slave_bitrate, slave_fd)
    from kinova_bcil.recording.writer import RecordingFile

    lv = live_view(view, view_save, setup.loop.control_period)
    try:
        rig = (Rig.simulated(setup, mop_length, with_master=False, slave=slave) if is_sim(slave_interface)
               else Rig.real(slave, setup=setup, mop_length=mop_length))
        with rig, RecordingFile(record_file, resume=True) if record_file else contextlib.nullcontext() as rec:
            report = rig.play(
                predictor, duration, replay=replay, change=ch, realtime=realtime,
                listeners=[lv] if lv is not None else [], label=label, blend_in=blend_in, video=spec, record=rec,
                kind="play",  # not a demonstration: training leaves it out unless asked (learning.dataset)
                notes=f"bcil play: {label}; master = prediction" + (f"; length change {change}" if change else ""),
                task=task,
            )
    finally:
        close_view(lv, view_save)
    print_summary(report.result)
    m = report.metrics
    click.echo(table(["task metric", "value"], [
        ["contact share of stroke time %", 100 * m.contact_share], ["pad force mean N", m.force_mean],
        ["pad force rms N", m.force_rms], ["pad force peak N", m.force_peak], ["excess-force events", m.excess_events],
        ["stroke length m", m.stroke_length], ["stroke frequency Hz", m.stroke_frequency],
    ]))
    if record_file:
        click.echo(f"recorded the run in {record_file}")
    if video:
        click.echo(f"wrote the video to {video}")
    if not is_sim(slave_interface):
        click.echo(f"verdict: none under the {task.title()}: the real arms carry no pad signals to judge by")
        return
    if predictor is not None and shipped_dir is not None:
        refs = shipped_references(task, shipped_dir)
    elif predictor is not None:
        from kinova_bcil.tasks.spec import training_references

        ck = predictor.checkpoint
        path = Path(model) / "best.pt" if model is not None and Path(model).is_dir() else Path(str(model))
        refs = training_references(task, ck.files, ck.fingerprint, path)
    else:
        from kinova_bcil.tasks.spec import file_references

        refs = file_references(task, [Path(str(replay_file))], str(replay_file))
    print_verdict(task, report, refs)


def shipped_model(model: str) -> Path | None:
    """The folder of a shipped policy when MODEL names one and no file or folder of that name exists (which wins);
    None for a path.

    :raises click.BadParameter: neither a path nor a shipped policy's name"""
    from kinova_bcil.learning import shipped

    if Path(model).exists():
        return None
    found = shipped.folder(model)
    if found is None:
        have = ", ".join(shipped.names()) or "none"
        raise click.BadParameter(f"'{model}' is no file or folder, nor a shipped policy's name (shipped: {have})",
                                 param_hint="MODEL")
    click.echo(shipped.describe(found))
    return found


def shipped_references(task: TaskSpec, path: Path) -> dict[str, Reference]:
    """The demonstrations' figures stored with a shipped policy, when it was scored under this task spec; the spec's
    fallback, saying why, under another."""
    from kinova_bcil.learning import shipped
    from kinova_bcil.tasks.spec import Reference, fallback_references

    stored = shipped.provenance(path).get("task_fingerprint")
    if stored != task.fingerprint():
        return fallback_references(task, f"the shipped policy's demonstrations were scored under another task spec "
                                         f"({stored}, not {task.fingerprint()})")
    out = {}
    for name, d in shipped.references_of(path).items():
        # JSON null is a NaN figure, but a null fallback_contact means the demonstrations were read: it stays None
        d = {k: (v if k == "fallback_contact" else float("nan") if v is None else tuple(v) if isinstance(v, list)
                 else v) for k, v in d.items()}
        out[name] = Reference(**d)
    return out


def print_verdict(task: TaskSpec, report: PlayReport, refs: dict[str, Reference]) -> None:
    """The run judged under the task spec's pass mark (a table beside the demonstrations' figures and the bound),
    then under its strict profile, on stdout."""
    from kinova_bcil.tasks.spec import judge_run

    tr, done = report.trace, bool(report.result.completed)
    v, strict = (judge_run(task, name, tr.t, tr.pad_force, tr.pad_xy, done, refs[name]) for name in PROFILES)
    ref, k, tol = v.reference, v.strokes, task.tolerance
    lo, hi = ref.first_stroke_range
    within = "within {:.0f}% of {:.4g}".format
    click.echo(f"verdict under the {task.title()}: {v.text()}")
    click.echo(table(["under the task spec", "run", "to meet"], [
        [f"strokes in {task.stroke_window[0]:g}-{task.stroke_window[1]:g} s", k.count, f"at least {task.min_strokes}"],
        ["stroke period mean s", k.period_mean, within(100 * tol.period, ref.period)],
        ["stroke interval mean s", k.interval_mean,
         within(100 * tol.interval, ref.interval) if tol.interval is not None else "not judged"],
        ["stroke length mean m", k.length_mean, within(100 * tol.length, ref.length)],
        ["pad on desk % of stroke time", 100 * k.contact_share, f"at least {100 * v.contact_bound:.1f} "
                                                                 f"({v.contact_rule})"],
        ["first stroke starts s", v.first_stroke, f"not judged; demonstrations {lo:.1f}-{hi:.1f}"],
        ["excess-force events", v.excess_events, f"none above {task.safe_force:g} N"],
    ]))
    click.echo(f"demonstrations: {ref.source}")
    s = task.strict
    click.echo(f"strict ({s.play_duration:g} s, strokes in {s.stroke_window[0]:g}-{s.stroke_window[1]:g} s, pad "
               f"down {100 * strict.contact_bound:.1f}%): {strict.strokes.count} strokes, {strict.text()}")
