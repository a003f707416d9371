"""``recorder``: record motor-babbling logs of a simulated arm."""
from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import click
import numpy as np

from pipeline import __version__
from pipeline.cli.common import progress, run, warn, with_example
from pipeline.errors import ConfigError, OutputError
from pipeline.io.files import work_directory

from .arms import builtin_arm_description, builtin_arm_names, load_arm
from .babble import (
    PAPER_NOISE_DEG_PER_AXIS,
    PAPER_NOISE_MM_PER_AXIS,
    ObserveMode,
    RecordSettings,
    record,
)
from .scenarios import builtin_scenario_description, builtin_scenario_names, load_scenario


@click.group(help="Record motor-babbling logs (MCAP, ROS 2 messages) of a simulated arm watched by a camera.")
@click.version_option(__version__, prog_name="recorder")
def cli() -> None:
    pass


@cli.command("arms", help="List the built-in arms.")
@click.option("--json", "as_json", is_flag=True, help="Print {name: description} as JSON on stdout.")
def arms_command(as_json: bool) -> None:
    if as_json:
        click.echo(json.dumps({name: builtin_arm_description(name) for name in builtin_arm_names()}, indent=1))
        return
    for name in builtin_arm_names():
        click.echo(f"{name:10s} {builtin_arm_description(name)}")


@cli.command("scenarios", help="List the built-in fault scenarios.")
@click.option("--json", "as_json", is_flag=True, help="Print {name: description} as JSON on stdout.")
def scenarios_command(as_json: bool) -> None:
    if as_json:
        click.echo(json.dumps({name: builtin_scenario_description(name) for name in builtin_scenario_names()},
                              indent=1))
        return
    for name in builtin_scenario_names():
        click.echo(f"{name:18s} {builtin_scenario_description(name)}")


@cli.command("record", help="Record a babbling log: random joint targets, faults on schedule, a camera watching.")
@click.option("--arm", default="sturm6", show_default=True, help="Built-in arm name, arm spec YAML, or URDF path.")
@click.option("--fiducials", "fiducials", default=None,
              help="Fiducial placement YAML, or 'auto' (required with a URDF arm; see `recorder placement`), or "
                   "'end-effector': only the last link's fiducials (any arm; one part behind every joint).")
@click.option("--joints", default=None,
              help="URDF arm: comma-separated joints to babble (default: the arm chain's joints; mimic joints, "
                   "their masters and fingers are the gripper's, read from the URDF's structure).")
@click.option("--scenario", default="babble", show_default=True, help="Built-in scenario name or scenario YAML.")
@click.option("--steps", default=400, show_default=True, type=click.IntRange(min=1), help="Babbling steps to record.")
@click.option("--seed", default=0, show_default=True, type=int, help="Random seed (same seed, same log).")
@click.option("--observe", type=click.Choice([m.value for m in ObserveMode]), default="camera", show_default=True,
              help="camera: render frames; synthetic: ground-truth poses plus noise (fast mode).")
@click.option("--noise", "noise_preset", type=click.Choice(["none", "paper"]), default=None,
              help="Synthetic noise preset; 'paper' is 44 mm / 15 deg RMS in 3D (25.4 mm / 8.66 deg per axis).")
@click.option("--noise-mm", type=float, default=None, help="Synthetic translation noise, sigma per axis (mm).")
@click.option("--noise-deg", type=float, default=None, help="Synthetic rotation noise, sigma per axis (degrees).")
@click.option("--dropout", type=click.FloatRange(0.0, 1.0, max_open=True), default=0.0, show_default=True,
              help="Synthetic: fraction of part observations dropped.")
@click.option("--motion", type=click.Choice(["drive", "teleport", "continuous"]), default="drive", show_default=True,
              help="drive: position control to each target, a frame when settled; teleport: place the joints "
                   "there, then settle (fast); continuous: a smooth trajectory through random targets that never "
                   "stops, a frame every 1/--fps s (scenario steps count the targets it passes, as in the other "
                   "modes; --steps is not used).")
@click.option("--duration-s", type=float, default=20.0, show_default=True,
              help="--motion continuous: seconds to record.")
@click.option("--fps", type=float, default=30.0, show_default=True, help="--motion continuous: camera frame rate.")
@click.option("--rate-hz", type=float, default=200.0, show_default=True,
              help="--motion continuous: rate of the commands and measured joint states.")
@click.option("--camera-latency-ms", type=float, default=0.0, show_default=True,
              help="--motion continuous: a frame is stamped this long after its exposure's mid-time (a driver "
                   "stamping frames on arrival).")
@click.option("--exposure-ms", type=float, default=0.0, show_default=True,
              help="--motion continuous: exposure time; the frame is the mean of renders across it (motion blur, "
                   "two renders a frame instead of one).")
@click.option("--distortion", default=None,
              help="--motion continuous: plumb_bob lens distortion k1,k2,p1,p2,k3 applied to the frames and "
                   "written in CameraInfo (e.g. -0.12,0.03,0,0,0).")
@click.option("--pixel-noise", type=float, default=0.0, show_default=True,
              help="--motion continuous: sensor noise, sigma in grey levels.")
@click.option("--image-format", type=click.Choice(["png", "jpeg"]), default="png", show_default=True,
              help="Encoding of the camera frames in the log.")
@click.option("--chunk-steps", type=click.IntRange(min=1), default=10, show_default=True,
              help="Close an MCAP chunk every this many steps: what a recording killed mid-way keeps, and how far "
                   "a reader following the log (`pipeline detect --follow`) lags behind.")
@click.option("--width", type=int, default=None, help="Override the camera image width (pixels).")
@click.option("--height", type=int, default=None, help="Override the camera image height (pixels).")
@click.option("--camera-eye", type=float, nargs=3, default=None, help="Override the camera position X Y Z (m).")
@click.option("--camera-target", type=float, nargs=3, default=None, help="Override the point the camera looks at (m).")
@click.option("--supersample", type=click.IntRange(1, 4), default=None,
              help="Render at N times the resolution (1-4) and average down, as a real sensor integrates light "
                   "over each pixel: sharper sub-pixel marker edges, N^2 times the rendering work.")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False, path_type=Path), help="Output .mcap file.")
@click.option("--force", is_flag=True, help="Overwrite an existing output file.")
@click.option("--json", "as_json", is_flag=True, help="Print the recording summary as JSON on stdout.")
def record_command(arm: str, fiducials: str | None, joints: str | None, scenario: str, steps: int, seed: int, observe: str,
                   noise_preset: str | None, noise_mm: float | None, noise_deg: float | None, dropout: float,
                   motion: str, duration_s: float, fps: float, rate_hz: float, camera_latency_ms: float,
                   exposure_ms: float, distortion: str | None, pixel_noise: float, image_format: str,
                   chunk_steps: int, width: int | None, height: int | None,
                   camera_eye: tuple[float, ...] | None, camera_target: tuple[float, ...] | None,
                   supersample: int | None, output: Path, force: bool, as_json: bool) -> None:
    from .continuous import ContinuousSettings, record_continuous

    _check_output(output, force)
    settings = replace(_settings(steps, seed, observe, noise_preset, noise_mm, noise_deg, dropout, image_format, motion),
                       chunk_steps=chunk_steps)
    moving = None
    if motion == "continuous":
        moving = ContinuousSettings(duration_s=duration_s, fps=fps, rate_hz=rate_hz,
                                    camera_latency_ms=camera_latency_ms, exposure_ms=exposure_ms,
                                    distortion=_distortion(distortion), pixel_noise=pixel_noise)
        steps = moving.frames
        settings = replace(settings, steps=steps)  # the recording's metadata counts its frames
    else:
        given = [o for o, v, d in (("--camera-latency-ms", camera_latency_ms, 0.0), ("--exposure-ms", exposure_ms, 0.0),
                                   ("--distortion", distortion, None), ("--pixel-noise", pixel_noise, 0.0))
                 if v != d]
        if given:
            raise ConfigError(f"{given[0]} applies to --motion continuous only (stop-and-go frames are taken at rest)")
    _warn_noise_free(settings, noise_preset)
    with work_directory("recorder-arm-") as tmp_dir:
        model = load_arm(arm, fiducials=fiducials, workdir=tmp_dir, joints=_joint_list(joints))
        model = _override_camera(model, width, height, camera_eye, camera_target, supersample)
        scen = load_scenario(scenario, model)
        # (a continuous log counts targets, not frames: record_continuous refuses an event it cannot reach)
        late = [e.step for e in scen.events if e.step >= steps] if moving is None else []
        if late:
            warn(f"{len(late)} scenario event(s) from step {min(late)} on lie beyond "
                 f"--steps {steps} and will not happen", program="recorder")
        with progress(steps, f"recording {model.name}/{scen.name}") as bar:
            if moving is not None:
                summary = record_continuous(model, scen, settings, moving, output, force=force, progress=bar.update)
            else:
                summary = record(model, scen, settings, output, force=force, progress=bar.update)
    rates = summary.observed_rate or summary.in_view_rate
    label = "observed" if summary.observed_rate else "in view"
    click.echo(f"wrote {summary.path}: {summary.steps} steps, {summary.sim_seconds:.1f} s simulated, "
               f"{len(summary.events)} fault events; {label} per part: "
               + ", ".join(f"{p} {r:.0%}" for p, r in rates.items()), err=True)
    if summary.unjammed:
        click.echo(f"recorder: note: {summary.unjammed} driven step(s) got caught on the way and were placed at "
                   "their targets", err=True)
    hidden = [p for p, r in summary.in_view_rate.items() if r < 0.5]
    if hidden:
        warn(f"part(s) {', '.join(hidden)} were in the camera's view in less than half of "
             "the steps; check the camera pose and the fiducial placement", program="recorder")
    if as_json:
        click.echo(json.dumps({"path": str(summary.path), "steps": summary.steps, "sim_seconds": summary.sim_seconds,
                               "in_view_rate": summary.in_view_rate, "observed_rate": summary.observed_rate,
                               "rejected_commands": summary.rejected_commands, "unjammed": summary.unjammed,
                               "events": summary.events}, indent=1))


def _distortion(text: str | None) -> tuple[float, float, float, float, float]:
    if text is None:
        return (0.0, 0.0, 0.0, 0.0, 0.0)
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise ConfigError(f"--distortion: expected five comma-separated numbers k1,k2,p1,p2,k3, got {text!r}") from None
    if len(values) != 5:
        raise ConfigError(f"--distortion: expected five comma-separated numbers k1,k2,p1,p2,k3, got {len(values)}")
    return (values[0], values[1], values[2], values[3], values[4])


def _joint_list(joints: str | None) -> tuple[str, ...] | None:
    if joints is None:
        return None
    names = tuple(j.strip() for j in joints.split(",") if j.strip())
    if not names:
        raise ConfigError("--joints: expected comma-separated joint names")
    return names


@cli.command("placement", help="Print and check a fiducial placement on a URDF arm (or a built-in arm): the parts' "
                               "links and frames, the commanded joints between neighbouring parts, each part's "
                               "predicted visibility over random configurations and the fraction of rendered frames "
                               "perception poses it in; the placement YAML on stdout (--fiducials auto places it).")
@click.argument("urdf")
@click.option("--fiducials", "fiducials", default="auto", show_default=True,
              help="A placement YAML, or 'auto' (a built-in arm, spec or placement file places its own).")
@click.option("--joints", default=None, help="Comma-separated joints to babble (default: all but a gripper's).")
@click.option("--configurations", default=200, show_default=True, type=click.IntRange(min=1),
              help="Random collision-free configurations to predict visibility over.")
@click.option("--render", "render", default=40, show_default=True, type=click.IntRange(min=0),
              help="Render the first K of them with the recorder's camera and run the pipeline's perception on the "
                   "frames (about 0.1 s a frame at 640x480); 0 skips it.")
@click.option("--seed", default=0, show_default=True, type=int, help="Random seed of the configurations.")
@click.option("--json", "as_json", is_flag=True, help="Print the check as JSON on stdout (instead of the YAML).")
def placement_command(urdf: str, fiducials: str, joints: str | None, configurations: int, render: int, seed: int,
                      as_json: bool) -> None:
    from .arms import AUTO_FIDUCIALS, is_urdf_arm
    from .placement import check_placement

    # a built-in arm, spec or placement file places its own fiducials
    fiducials_arg = None if fiducials == AUTO_FIDUCIALS and not is_urdf_arm(urdf) else fiducials
    with work_directory("recorder-arm-") as tmp_dir:
        model = load_arm(urdf, fiducials=fiducials_arg, workdir=tmp_dir, joints=_joint_list(joints))
        report = check_placement(model, tmp_dir, configurations=configurations, seed=seed, render=render)
    for p in report["parts"]:
        rendered = "" if p["rendered"] is None else f", posed in {p['rendered']:.0%} of {report['rendered_frames']} rendered"
        click.echo(f"{p['part']:24s} on {p['link']:20s} cube {p['marker_size'] * 1e3:.0f} mm, predicted visible in "
                   f"{p['visible']:.0%} (in view {p['in_view']:.0%}){rendered}, from its parent {p['parent']} over "
                   f"{len(p['joints_from_parent'])} joint(s) {', '.join(p['joints_from_parent'])}", err=True)
    for w in report["warnings"]:
        warn(w, program="recorder")
    if as_json:
        click.echo(json.dumps(report, indent=1))
    else:
        click.echo(model.source_text if model.source_kind == "urdf" else "", nl=False)


def _check_output(output: Path, force: bool) -> None:
    if output.exists() and not force:
        raise OutputError(f"{output} exists; pass --force to overwrite it")
    if output.suffix != ".mcap":
        raise ConfigError(f"output {output} should end in .mcap")


def _warn_noise_free(settings: RecordSettings, noise_preset: str | None) -> None:
    if settings.observe is ObserveMode.SYNTHETIC and settings.noise_mm == 0 and settings.noise_deg == 0 \
            and noise_preset != "none":
        warn("--observe synthetic without --noise, --noise-mm or --noise-deg records exact "
             "poses: `pipeline fit --theta auto` cannot estimate thresholds from them (pass --noise paper, or "
             "--noise none to mean it)", program="recorder")


def _settings(steps: int, seed: int, observe: str, noise_preset: str | None, noise_mm: float | None,
              noise_deg: float | None, dropout: float, image_format: str, motion: str) -> RecordSettings:
    mode = ObserveMode(observe)
    if mode is ObserveMode.CAMERA and (noise_preset or noise_mm or noise_deg or dropout):
        raise ConfigError("--noise, --noise-mm, --noise-deg and --dropout apply to --observe synthetic only "
                          "(the camera's noise is the perception's own)")
    mm, deg = 0.0, 0.0
    if noise_preset == "paper":
        mm, deg = PAPER_NOISE_MM_PER_AXIS, PAPER_NOISE_DEG_PER_AXIS
    mm = noise_mm if noise_mm is not None else mm
    deg = noise_deg if noise_deg is not None else deg
    return RecordSettings(steps=steps, seed=seed, observe=mode, noise_mm=mm, noise_deg=deg, dropout=dropout,
                          image_format=image_format, teleport=motion == "teleport")


@cli.command("trajectory", help="Write a trajectory of reachable waypoints (forward kinematics of random "
                                "configurations) for `recorder follow`.")
@click.option("--arm", default="sturm4", show_default=True, help="Built-in arm name, arm spec YAML, or URDF path.")
@click.option("--fiducials", "fiducials", default=None, help="Fiducial placement YAML (required with a URDF arm).")
@click.option("--waypoints", default=30, show_default=True, type=int, help="Waypoints in the trajectory.")
@click.option("--anchors", default=6, show_default=True, type=int,
              help="Random configurations the path passes through (joint-space interpolation between them).")
@click.option("--part", default=None, help="The part to steer (default: the end-effector).")
@click.option("--seed", default=0, show_default=True, type=int, help="Random seed (same seed, same trajectory).")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False, path_type=Path), help="Output .json file.")
@click.option("--force", is_flag=True, help="Overwrite an existing output file.")
@click.option("--json", "as_json", is_flag=True, help="Also print the trajectory written as JSON on stdout.")
def trajectory_command(arm: str, fiducials: str | None, waypoints: int, anchors: int, part: str | None, seed: int,
                       output: Path, force: bool, as_json: bool) -> None:
    from pipeline.io.files import write_json

    from .follow import make_trajectory

    if output.exists() and not force:
        raise OutputError(f"{output} exists; pass --force to overwrite it")
    with work_directory("recorder-arm-") as tmp_dir:
        traj = make_trajectory(load_arm(arm, fiducials=fiducials, workdir=tmp_dir), waypoints, seed,
                               anchors=anchors, part=part)
    write_json(output, traj.to_json())
    click.echo(f"wrote {output}: {len(traj.points)} waypoints for {traj.part} in {traj.frame}", err=True)
    if as_json:
        click.echo(json.dumps(traj.to_json(), indent=1))


@cli.command("follow", help="Drive the arm through a trajectory by IK on a learned body schema (closed loop), "
                            "optionally babbling with online adaptation first.")
@click.option("--arm", default="sturm4", show_default=True, help="Built-in arm name, arm spec YAML, or URDF path.")
@click.option("--fiducials", "fiducials", default=None, help="Fiducial placement YAML (required with a URDF arm).")
@click.option("--scenario", default="babble", show_default=True,
              help="Faults on schedule, counted in this log's steps (built-in name or scenario YAML).")
@click.option("--schema", "schema_dir", required=True, type=click.Path(path_type=Path),
              help="A schema directory (pipeline select / analytic) or a monitor state (pipeline detect --state).")
@click.option("--trajectory", "trajectory_file", required=True, type=click.Path(path_type=Path),
              help="Waypoints: a `recorder trajectory` JSON, or a CSV with columns x, y, z (m, camera frame).")
@click.option("--part", default=None, help="The part to steer (default: the trajectory's).")
@click.option("--adapt-steps", default=0, show_default=True, type=int,
              help="Babble this many steps with online adaptation before following (needs a monitor: "
                   "a --state schema, or any schema with --adapt).")
@click.option("--max-adapt-steps", default=300, show_default=True, type=int,
              help="Give up when the adapting schema has no valid tree after this many babbling steps.")
@click.option("--adapt/--static", default=None,
              help="Keep adapting the schema while following (default: adapt when given a monitor state).")
@click.option("--corrections", default=0, show_default=True, type=int,
              help="Visual re-aiming steps per waypoint (observe the miss, aim again); 0 = the paper's open loop.")
@click.option("--seed", default=0, show_default=True, type=int, help="Random seed of babbling and noise.")
@click.option("--observe", type=click.Choice([m.value for m in ObserveMode]), default="camera", show_default=True,
              help="camera: render frames; synthetic: ground-truth poses plus noise (fast mode).")
@click.option("--noise", "noise_preset", type=click.Choice(["none", "paper"]), default=None,
              help="Synthetic noise preset; 'paper' is 44 mm / 15 deg RMS in 3D.")
@click.option("--noise-mm", type=float, default=None, help="Synthetic translation noise, sigma per axis (mm).")
@click.option("--noise-deg", type=float, default=None, help="Synthetic rotation noise, sigma per axis (degrees).")
@click.option("--dropout", type=click.FloatRange(0.0, 1.0, max_open=True), default=0.0, show_default=True,
              help="Synthetic: fraction of part observations dropped.")
@click.option("--motion", type=click.Choice(["drive", "teleport"]), default="drive", show_default=True,
              help="drive: position control to each target; teleport: place the joints there, then settle.")
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=False, path_type=Path), help="Output .mcap file.")
@click.option("--state-out", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Save the adapted monitor here afterwards (for the next log).")
@click.option("--params", "params_file", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="params.yaml whose `detect` block sets the monitor's windows and thresholds.")
@click.option("--force", is_flag=True, help="Overwrite an existing output file.")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON on stdout.")
def follow_command(arm: str, fiducials: str | None, scenario: str, schema_dir: Path, trajectory_file: Path,
                   part: str | None, adapt_steps: int, max_adapt_steps: int, adapt: bool | None, corrections: int, seed: int, observe: str,
                   noise_preset: str | None, noise_mm: float | None, noise_deg: float | None, dropout: float,
                   motion: str, output: Path, state_out: Path | None, params_file: Path | None, force: bool,
                   as_json: bool) -> None:
    from pipeline.io.params import stage_params
    from pipeline.io.schemas import load_schema
    from pipeline.io.state import STATE_JSON, load_monitor, save_monitor
    from pipeline.learn.schema import BodySchema
    from pipeline.monitor import Monitor, MonitorParams
    from pipeline.stages.control import load_control_schema

    from .follow import FollowSettings, follow, load_trajectory

    _check_output(output, force)
    settings = _settings(1, seed, observe, noise_preset, noise_mm, noise_deg, dropout, "png", motion)
    traj = load_trajectory(trajectory_file, part)
    is_state = (schema_dir / STATE_JSON).is_file()
    adapting = adapt if adapt is not None else (is_state or adapt_steps > 0)
    monitor_params = stage_params(MonitorParams, "detect", params_file, {})
    model: BodySchema | Monitor
    if adapting:
        model = load_monitor(schema_dir) if is_state else Monitor(load_schema(schema_dir), params=monitor_params)
    else:
        model = load_control_schema(schema_dir)
    if state_out is not None and not isinstance(model, Monitor):
        raise ConfigError("--state-out saves an adapting monitor; add --adapt")
    if adapting:  # the monitor learns from what it observes: exact poses are worth a warning
        _warn_noise_free(settings, noise_preset)
    fs = FollowSettings(record=settings, adapt_steps=adapt_steps, max_adapt_steps=max(max_adapt_steps, adapt_steps),
                        corrections=corrections)
    with work_directory("recorder-arm-") as tmp_dir:
        arm_model = load_arm(arm, fiducials=fiducials, workdir=tmp_dir)
        scen = load_scenario(scenario, arm_model)
        total = adapt_steps + len(traj.points) * (corrections + 1)
        with progress(total, f"following with {arm_model.name}") as bar:
            summary = follow(arm_model, scen, model, traj, fs, output, force=force, progress=bar.update)
    if state_out is not None and isinstance(model, Monitor):
        save_monitor(model, state_out)
    e = np.array(summary.errors_m)
    click.echo(f"wrote {summary.path}: {summary.adapt_steps} babbling steps, then {summary.waypoints} waypoints; "
               f"control error {e.mean() * 1e3:.1f} +- {2 * e.std() * 1e3:.1f} mm (mean +- 2 std, ground truth), "
               f"IK converged at {summary.converged}", err=True)
    if as_json:
        click.echo(json.dumps({"path": str(summary.path), "steps": summary.steps, "adapt_steps": summary.adapt_steps,
                               "waypoints": summary.waypoints, "errors_m": summary.errors_m,
                               "converged": summary.converged, "events": summary.events}, indent=1))


def _override_camera(model, width, height, eye, target, supersample=None):  # type: ignore[no-untyped-def]
    import dataclasses

    changes = {}
    if supersample is not None:
        if not 1 <= supersample <= 4:
            raise ConfigError(f"--supersample must be from 1 to 4, got {supersample}")
        changes["supersample"] = supersample
    if width is not None:
        changes["width"] = width
    if height is not None:
        changes["height"] = height
    if eye is not None:
        changes["eye"] = tuple(eye)
    if target is not None:
        changes["target"] = tuple(target)
    if not changes:
        return model
    if (width is not None and width < 16) or (height is not None and height < 16):
        raise ConfigError("--width and --height must be at least 16 pixels")
    return dataclasses.replace(model, camera=dataclasses.replace(model.camera, **changes))


#: command name -> an example, shown at the end of the command's --help
EXAMPLES = {
    "arms": "recorder arms",
    "scenarios": "recorder scenarios",
    "record": "recorder record --arm sturm6 --scenario blocked-joint --steps 300 -o run.mcap",
    "placement": "recorder placement robot.urdf --fiducials auto --render 2",
    "trajectory": "recorder trajectory --arm sturm4 --waypoints 30 -o trajectory.json",
    "follow": "recorder follow --arm sturm4 --schema model --trajectory trajectory.json -o following.mcap",
}
for _name, _example in EXAMPLES.items():
    with_example(cli.commands[_name], _example)
cli.epilog = "\b\nExample (then `pipeline detect run.mcap -o run`):\n  " + EXAMPLES["record"]


def main() -> None:
    run(cli, "recorder")


if __name__ == "__main__":
    main()
