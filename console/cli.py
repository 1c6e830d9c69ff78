"""The ``tiltscan`` command line.

Exit codes: 0 when a command ran to completion (whatever a run's outcome), 2 on bad arguments,
a bad scenario or a bad config file, with a message naming what is wrong.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import threading
import time
from pathlib import Path

from console.edge import DEFAULT_MAX_CLIENTS
from console.frontier_cmd import MODES as FRONTIER_MODES
from console.lod import LodSettings
from console.session import DEFAULT_SPEED, SPEEDS
from core.config import BUDGETS, ODOMETRY_NOISES, RAYCAST_BACKENDS
from core.io.rosbag import EXPORT_SONAR_AS, SONAR_LAYOUTS
from core.io.schemas import COMPRESSIONS
from sim.bench.table import PARTS as BENCH_PARTS
from sim.experiments.campaign import EXECUTORS

LOD_DEFAULTS = LodSettings()

__all__ = ["build_parser", "configure_logging", "main"]

LOG_FORMAT = "%(asctime)s %(levelname)-7s %(name)s: %(message)s"
logger = logging.getLogger(__name__)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # argparse's own exit code for usage errors is 2 as well
        self.print_usage(sys.stderr)
        self.exit(2, f"{self.prog}: error: {message}\n")


def _cmd_sim(args) -> int:
    from sim.openloop import run_open_loop
    from sim.scenario import load_scenario

    scenario = load_scenario(args.scenario, seed=args.seed)
    if args.labels and args.out is None:
        raise ValueError("--labels: the masks go beside the images: give --out DIR")
    summary = run_open_loop(
        scenario, seconds=args.seconds, out_dir=args.out, max_images=args.images, seed=args.seed, labels=args.labels
    )
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        s = summary
        print(
            f"{s['scenario']}: {s['sim_time_s']:.1f} s simulated in {s['wall_time_s']:.1f} s; "
            f"{s['frames']} frames of {s['rays_per_frame']} rays, sonar median {s['sonar_frame_ms']['median']:.1f} ms, "
            f"physics {s['physics_realtime_factor']:.0f}x real time, {s['collisions']} collisions"
        )
        if s["images"]:
            print(f"{len(s['images'])} fan images in {s['out_dir']}/")
        if s.get("masks"):
            print(
                f"{len(s['masks'])} masks in {s['out_dir']}/masks/ (0 background, 1 wall, 2 object); "
                "the fan's geometry in fan.json"
            )
    return 0


def add_fan_geometry_arguments(p: argparse.ArgumentParser, *, ranges: bool = False, polar: bool = True) -> None:
    """The fan-geometry flags of the image commands (read by console.frontier_cmd.geometry_from_args);
    with ``ranges`` also ``--range-m`` and ``--hfov-deg``; without ``polar`` no ``--polar``."""
    from console.frontier_cmd import GEOMETRY_CHOICES

    if ranges:
        p.add_argument("--range-m", type=float, default=None, help="the range of the fan's far arc [m]")
        p.add_argument("--hfov-deg", type=float, default=None, help="the horizontal aperture [deg]")

    p.add_argument(
        "--geometry",
        choices=GEOMETRY_CHOICES,
        default=None,
        help="auto: fit apex, aperture, near/far arcs and x/y scale to the fan's outline (needs --range-m); "
        "standard (default): apex at the bottom centre, range_m at the top row",
    )
    p.add_argument("--apex-px", default=None, metavar="X,Y", help="the apex pixel (may lie below the image)")
    p.add_argument("--min-range-m", type=float, default=None, help="the near range [m]: the fan starts at this arc")
    p.add_argument(
        "--scale-xy",
        type=float,
        default=None,
        help="metres per pixel along x / along y of a resized image (default 1; y: range_m / (apex row + 1))",
    )
    p.add_argument(
        "--metres-per-px", default=None, metavar="MX,MY", help="both pixel scales [m/px] (instead of --scale-xy)"
    )
    if not polar:
        return
    p.add_argument(
        "--polar",
        action="store_true",
        help="the image is polar: columns = beams over the aperture (right to left), rows = range bins (near first)",
    )


def _fan_geometry_flags(args) -> dict:
    """The fan-geometry flags of :func:`add_fan_geometry_arguments` as keywords of the image commands."""
    return {name: getattr(args, name) for name in ("geometry", "apex_px", "min_range_m", "scale_xy", "metres_per_px")}


def _cmd_frontier_eval(args) -> int:
    from console.frontier_eval_cmd import run_frontier_eval_command

    result = run_frontier_eval_command(
        args.images_dir,
        args.masks_dir,
        mode=args.mode,
        range_m=args.range_m,
        hfov_deg=args.hfov_deg,
        tolerance_pct=args.tolerance_pct,
        overrides=_overrides(args),
        out=args.out,
        **_fan_geometry_flags(args),
    )
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        o = result["overall"]

        def fmt(v):
            return "-" if v is None else f"{v:.3f}"

        print(
            f"{o['images']} images, {o['truth']} rays with truth: F1 {fmt(o['f1'])}, precision {fmt(o['precision'])}, "
            f"recall {fmt(o['recall'])}, median error {fmt(o['median_error_m'])} m; misses: {o['no_point']} no point, "
            f"{o['too_early']} too early, {o['too_late']} too late; {o['spurious']} spurious"
        )
        if result["unmatched_images"]:
            print(f"skipped (no mask): {', '.join(result['unmatched_images'])}")
    return 0


def _cmd_frontier(args) -> int:
    from console.frontier_cmd import run_frontier_command

    result = run_frontier_command(
        args.image,
        range_m=args.range_m,
        hfov_deg=args.hfov_deg,
        threshold=args.threshold,
        mode=args.mode,
        out=args.out,
        ping=args.ping,
        **_fan_geometry_flags(args),
        polar=args.polar,
    )
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(f"{result['count']} frontier points in {result['image']} ({result['ms']:.2f} ms)")
        if result.get("overlay"):
            print(f"overlay: {result['overlay']}")
    return 0


def _cmd_run(args) -> int:
    from sim.experiments.campaign import apply_overrides
    from sim.runner import mission_config, run_mission
    from sim.scenario import load_scenario

    if args.vehicle or args.sonar:
        return _cmd_run_live(args)
    if args.truth_report:
        raise ValueError("--truth-report: scores a live run; give --vehicle and --sonar too")
    scenario = load_scenario(args.scenario, seed=args.seed)
    log = None
    if args.plots:
        from sim.runner import RunLog

        log = RunLog()
    estimator = None if args.estimator is None else args.estimator == "on"
    config = apply_overrides(
        mission_config(scenario, sigma_m=args.sigma, noise=args.noise, estimator=estimator, budgets=args.budgets),
        _overrides(args),
    )
    recorder = None
    if args.fsync and not args.record:
        raise ValueError("--fsync: syncs the chunks of a recording; give --record FILE.mcap too")
    if args.record:
        from core.io.writer import Recorder

        recorder = Recorder(args.record, compression=args.record_compression, fsync=args.fsync)
    try:
        result = run_mission(
            scenario,
            seed=args.seed or 0,
            max_sim_s=args.max_sim_s,
            config=config,
            log=log,
            recorder=recorder,
        )
        if args.set:
            result["set"] = _overrides(args)
    finally:
        if recorder is not None:
            import time

            t0 = time.perf_counter()
            recorder.close()
            close_s = time.perf_counter() - t0
    if recorder is not None:
        result["recording"] = {
            "path": str(args.record),
            "messages": recorder.messages,
            "chunks": recorder.chunks_flushed,
            "close_s": round(close_s, 3),
            "chunk_close": recorder.chunk_close_stats(),
        }
    if args.plots:
        from sim.plots import write_plots

        result["plots"] = write_plots(args.plots, scenario=scenario, log=log)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        r = result
        print(
            f"{r['scenario']}: {'success' if r['success'] else 'FAILED'}, "
            f"{r['waypoints_reached']}/{r['waypoints_total']} waypoints, "
            f"{r['collisions']} collisions, {r['sim_time_s']:.0f} s simulated at {r['realtime_factor']:.1f}x real "
            "time, "
            f"min clearance {r['min_clearance_m']} m"
        )
    return 0


def _cmd_emulate(args) -> int:
    from sim.emulator.emulator import Emulator
    from sim.emulator.process import READY_PREFIX
    from sim.runner import mission_config
    from sim.scenario import load_scenario

    scenario = load_scenario(args.scenario, seed=args.seed)
    config = mission_config(scenario, sigma_m=args.sigma, noise=args.noise)
    config = config.set("raycast.backend", args.raycast)
    emulator = Emulator(
        scenario,
        config=config,
        seed=args.seed or 0,
        mavlink_url=args.mavlink,
        oculus_host=args.oculus_host,
        oculus_port=args.oculus_port,
        status_port=args.status_port or None,
        position_estimate=not args.no_position,
        report_path=args.report,
    )
    try:
        host, port = emulator.oculus_address
        emulator.write_report()  # a report exists from the moment it is ready
        print(
            f"{READY_PREFIX} mavlink={args.mavlink} oculus={host}:{port} status={args.status_port or 'off'}",
            file=sys.stderr,
            flush=True,
        )
        with _StopSignals() as signals:
            signals_stop = signals.stop
            stopper = threading.Thread(target=lambda: (signals_stop.wait(), emulator.stop.set()), daemon=True)
            stopper.start()
            report = emulator.run(seconds=args.seconds)
            signals_stop.set()
    finally:
        emulator.close()
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        r = report
        print(
            f"{r['scenario']}: {r['waypoints_reached']}/{r['waypoints_total']} waypoints reached by the true pose, "
            f"{r['collisions']} collisions, {r['path_length_m']:.1f} m travelled in {r['sim_time_s']:.0f} s, "
            f"{r['manual_control']['received']} MANUAL_CONTROL at {r['manual_control']['rate_hz']} Hz"
        )
    return 0


def _cmd_run_live(args) -> int:
    from console.live_run import run_live_mission
    from sim.experiments.campaign import apply_overrides
    from sim.runner import mission_config
    from sim.scenario import load_scenario

    if not (args.vehicle and args.sonar):
        raise ValueError("a live run needs both --vehicle mavlink:URL and --sonar oculus:HOST[:PORT]")
    for flag, value in (("--sigma", args.sigma), ("--noise", args.noise), ("--plots", args.plots)):
        if value is not None:
            raise ValueError(f"{flag}: does not apply to a live run (the vehicle's navigation is what it is)")
    scenario = load_scenario(args.scenario, seed=args.seed)
    estimator = None if args.estimator is None else args.estimator == "on"
    config = apply_overrides(mission_config(scenario, estimator=estimator, budgets=args.budgets), _overrides(args))
    recorder = None
    if args.record:
        from core.io.writer import Recorder

        recorder = Recorder(args.record, compression=args.record_compression, fsync=args.fsync)
    try:
        result = run_live_mission(
            scenario,
            vehicle=args.vehicle,
            sonar=args.sonar,
            config=config,
            max_s=args.max_sim_s,
            truth_report=args.truth_report,
            recorder=recorder,
        )
    finally:
        if recorder is not None:
            recorder.close()
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        r = result
        lat = r["ping_to_manual_control_ms"] or {}
        print(
            f"{r['scenario']} (live): {'success' if r['success'] else 'FAILED'} ({r['outcome']}), "
            f"{r.get('waypoints_reached', r['waypoints_reached_by_estimate'])}/{r['waypoints_total']} waypoints, "
            f"{r['flown_s']:.0f} s flown, ping to MANUAL_CONTROL median {lat.get('median')} ms"
        )
    return 0 if result["success"] else 1


def console_scenario_choices(scenario: str, workspace) -> tuple[str, ...]:
    """What the console's scenario list offers: ``scenario`` (the one it started with), the
    shipped names, then the workspace's ``scenarios/*.toml`` files (names relative to it)."""
    from sim.scenario import list_scenarios

    return tuple(dict.fromkeys([scenario, *list_scenarios(), *workspace.files(kind="scenario", under="scenarios")]))


class _StopSignals:
    """Ctrl-C (SIGINT) and SIGTERM, for the block, set :attr:`stop` instead of interrupting
    whatever the main thread is doing: the console then shuts down in order (the loop stops, a
    recording is closed, the stats are written) and exits 0. A second signal while it does is
    only logged. Signal handlers can be set from the main thread only; elsewhere (a test
    calling :func:`main` from a thread) this does nothing."""

    SIGNALS = ("SIGINT", "SIGTERM")

    def __init__(self) -> None:
        import threading

        self.stop = threading.Event()
        self.received: str | None = None
        self._previous: dict = {}

    def _handle(self, signum, frame) -> None:
        import signal

        name = signal.Signals(signum).name
        if self.stop.is_set():
            logger.warning("%s: already stopping (closing the session and any recording)", name)
            return
        self.received = name
        self.stop.set()

    def __enter__(self) -> _StopSignals:
        import signal
        import threading

        if threading.current_thread() is threading.main_thread():
            for name in self.SIGNALS:
                signum = getattr(signal, name)
                self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        import signal

        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous.clear()


def _cmd_console(args) -> int:
    with _StopSignals() as signals:  # from the start: a Ctrl-C during set-up also stops cleanly
        return _run_console(args, signals)


def _run_console(args, signals: _StopSignals) -> int:
    import os

    from console.access import resolve_passcode
    from console.app import ConsoleApp
    from console.session import Session
    from console.workspace import Workspace
    from sim.scenario import load_scenario

    # checked before anything starts; a bad one is a ValueError naming its source (exit 2)
    passcode, passcode_source = resolve_passcode(
        passcode=args.passcode, passcode_file=args.passcode_file, environ=os.environ
    )
    logger.info("console passcode: %s", "none" if passcode is None else f"from {passcode_source}")
    workspace = Workspace(args.workspace)  # a file in the way fails here (WorkspaceError: exit 2)
    try:
        lod = LodSettings(full_radius_m=args.lod_radius_m, voxel_m=args.lod_voxel_m)
    except ValueError as exc:
        raise ValueError(f"--lod-radius-m / --lod-voxel-m: {exc}") from None
    files = {"workspace": workspace, "allowed_scenarios": (args.scenario,)}
    logger.info("console: setting up %s (Ctrl-C or SIGTERM stops it)", args.replay or f"scenario {args.scenario}")
    if args.replay and args.fsync:
        raise ValueError("--fsync: a replay records nothing (it acts on recordings of a live session)")
    if check_live_options(args):  # the scenario gives the mission and the world box; no simulator
        from core.io.live import open_live_vehicle

        scenario = load_scenario(args.scenario, seed=args.seed)
        try:
            config = scenario.mission_config()
            live = open_live_vehicle(
                args.vehicle, args.sonar, config, sonar_status_port=config.live.oculus_status_port or None
            )
        except OSError as exc:  # a port in use, an address not on this machine
            raise ValueError(f"--vehicle: cannot open {args.vehicle}: {exc}") from None
        logger.info("console: live vehicle %s, sonar %s", args.vehicle, args.sonar)
        try:
            session = Session(scenario, speed=1.0, live_vehicle=live, **files)
        except BaseException:
            live.close()
            raise
        session.commands.set_recording_fsync(args.fsync, role="pilot")
    elif args.replay:  # a file that cannot be played raises RecordingError (a ValueError: exit 2)
        session = Session.from_recording(args.replay, ros_topics=_ros_topics(args), speed=SPEEDS[args.speed], **files)
        scenario = session.scenario
    else:
        scenario = load_scenario(args.scenario, seed=args.seed)
        session = Session(scenario, seed=args.seed, speed=SPEEDS[args.speed], **files)
        session.commands.set_recording_fsync(args.fsync, role="pilot")  # the operator's choice at start
    try:
        workspace.create()
        choices = console_scenario_choices(args.scenario, workspace)
        app = ConsoleApp(
            session,
            host=args.host,
            port=args.port,
            passcode=passcode,
            scenario_choices=choices,
            tls_cert=args.tls_cert,
            tls_key=args.tls_key,
            insecure=args.insecure,
            allow_origins=tuple(args.allow_origin),
            max_clients=args.max_clients,
            lod=lod,
        )
    except Exception:
        session.close()
        raise
    app.start()
    where = ""
    if args.host in ("", "0.0.0.0", "::"):
        where = f"; every interface: from another machine, {app.gateway.scheme}://<its address>:{app.port}"
    if session.live is not None:
        print(
            f"tiltscan console: live vehicle {args.vehicle}, sonar {args.sonar} "
            f"(the scenario {scenario.name} gives the mission and the world box)",
            flush=True,
        )
    print(
        f"tiltscan console: {app.url}  (scenario {scenario.name}; "
        f"{'pilot role needs the passcode' if app.access.needs_passcode else 'every client is a pilot'}{where}; "
        "Ctrl-C stops)",
        flush=True,
    )
    print(f"tiltscan console: the pilot's files are read and written in {workspace.root}", flush=True)
    t0 = time.monotonic()
    try:
        while not signals.stop.is_set() and (args.seconds is None or time.monotonic() - t0 < args.seconds):
            signals.stop.wait(0.2)
    finally:
        if signals.received is not None:
            logger.info("%s: stopping the console", signals.received)
        stats = {
            "url": app.url,
            "sim_time_s": round(session.vehicle.time_s, 3),
            "ticks": session.tick_stats(),
            "view_pushes": app.pushes,
            "cloud_points_sent": app.points_sent,
            "refused_requests": app.gateway.refusals,
            "stopped_by": signals.received or "time",
            "errors": app.errors + session.errors,
        }
        app.close()
    if args.stats_json:
        with open(args.stats_json, "w", encoding="utf-8") as fh:
            json.dump(stats, fh, indent=2)
    return 0


def _ros_topics(args):
    from core.io.rosbag import RosTopics

    return RosTopics(
        sonar=args.sonar_topic,
        odometry=args.odom_topic,
        joint_states=args.joint_topic,
        tilt_joint=args.tilt_joint,
        sonar_layout=args.sonar_layout,
    )


def _cmd_replay(args) -> int:
    from core.io.replay import run_replay
    from core.io.schemas import RecordingError

    config = None
    if args.config:
        from core.config import load_config

        config = load_config(args.config)
    try:
        result = run_replay(args.file, config=config, ros_topics=_ros_topics(args), max_s=args.max_s)
    except RecordingError as exc:
        print(f"tiltscan replay: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        r = result
        match = {None: "", True: ", equal to the recorded map bit for bit", False: ", DIFFERENT from the recorded map"}
        if r["cloud_matches_recording"] is False and r["cloud_agreement"] is not None:
            match[False] += f" (Jaccard index of the point sets {r['cloud_agreement']['jaccard']:.4f})"
        if r["snapshot"] is not None:
            print(f"started from the session's snapshot at {r['snapshot']['t_s']:.1f} s")
        print(
            f"{r['source']} ({r['kind']}): {r['replayed_s']:.1f} s, {r['frames']} frames, {r['odometry']} odometry, "
            f"{r['tilt']} tilt; {r['cloud_points']} points{match[r['cloud_matches_recording']]}; "
            f"{len(r.get('structures', []))} structures"
        )
        for s in r.get("structures", []):
            print(f"  structure at {s['center_m']} m, diameter {s['diameter_m']} m")
        if r["registrations_match_recording"] is not None:
            same = "equal to the recorded ones bit for bit" if r["registrations_match_recording"] else "DIFFERENT"
            if r["registration_comparison"] == "tolerance":  # begun mid-session: the map rebuilt in one pass
                tol, worst = r["registration_tolerance"], r["registration_max_difference"] or {}
                within = "within" if r["registrations_match_recording"] else "NOT within"
                same = (
                    f"corrections {within} {tol['offset_m']} m, {tol['heading_deg']} deg of the recorded ones "
                    f"(at most {worst.get('offset_m', 0.0):.3f} m, {worst.get('heading_deg', 0.0):.3f} deg apart; "
                    f"{len(r['registration_status_differences'])} sweeps with another status)"
                )
            print(f"{r['registrations']} registrations ({r['recorded_registrations']} recorded), {same}")
            for m in r["registration_mismatches"]:
                print(f"  sweep {m['index']} at {m['t_s']} s: {'; '.join(m['fields'])}")
        if r["file_error"]:
            print(f"file damaged: {r['file_error']}")
    return 0


def _cmd_recording(args) -> int:
    from core.io.reader import check_recording
    from core.io.schemas import RecordingError

    if args.action == "check":
        try:
            report = check_recording(args.file)
        except RecordingError as exc:
            print(f"tiltscan recording check: {exc}", file=sys.stderr)
            return 2
        if args.json:
            print(json.dumps(report, indent=2))
        else:
            state = "complete" if report["complete"] else "INCOMPLETE"
            print(
                f"{report['path']}: {state}, {report['size_bytes']} bytes, {report['chunks']} chunks "
                f"({report['bad_chunks']} bad), {report['messages']} messages over {report['duration_s']} s"
            )
            for topic, n in report["messages_by_topic"].items():
                print(f"  {topic:22s} {n:7d}  {report['schemas_by_topic'].get(topic, '')}")
            for p in report["problems"][:20]:
                print(f"  problem: {p}")
        return 0 if report["complete"] else 1
    if args.action == "export":
        from core.io.reader import read_recording
        from core.io.rosbag import export_ros2_bag

        if not args.ros2:
            print("tiltscan recording export: give --ros2 DIR", file=sys.stderr)
            return 2
        messages = (r.value for r in read_recording(args.file, topics=("/sonar/frame", "/odometry", "/tilt")))
        counts = export_ros2_bag(messages, args.ros2, topics=_ros_topics(args), sonar_as=args.sonar_as)
        print(
            json.dumps({"bag": str(args.ros2), "messages": counts}, indent=2)
            if args.json
            else f"{args.ros2}: " + ", ".join(f"{n} on {t}" for t, n in counts.items())
        )
        return 0
    if args.action == "import":
        from core.config import Config, load_config
        from core.io.raw_dive import import_raw_dive

        source = Path(args.file)
        if source.suffix != ".oculus":
            raise ValueError(f"recording import: {source}: expected the Oculus log of a live dive (NAME.oculus)")
        tlog = Path(args.tlog) if args.tlog else source.with_suffix(".tlog")
        if args.tlog and not tlog.is_file():
            raise ValueError(f"--tlog: {tlog}: no such file")
        out = Path(args.out) if args.out else source.with_suffix(".imported.mcap")
        config = load_config(args.config) if args.config else Config()
        result = import_raw_dive(
            oculus_path=source, tlog_path=tlog if tlog.is_file() else None, out_path=out, config=config
        )
        result["tlog"] = str(tlog) if tlog.is_file() else None
        print(
            json.dumps(result, indent=2)
            if args.json
            else f"{out}: "
            + ", ".join(f"{n} {k}" for k, n in result["messages"].items())
            + f" over {result['seconds']} s"
        )
        return 0
    raise ValueError(f"recording: unknown action {args.action!r}")


def _add_ros_topic_options(p) -> None:
    from core.io.rosbag import RosTopics

    d = RosTopics()
    p.add_argument("--sonar-topic", default=d.sonar, help=f"ROS 2 bags: the sonar topic (default {d.sonar})")
    p.add_argument(
        "--odom-topic", default=d.odometry, help=f"ROS 2 bags: nav_msgs/Odometry topic (default {d.odometry})"
    )
    p.add_argument(
        "--joint-topic",
        default=d.joint_states,
        help=f"ROS 2 bags: sensor_msgs/JointState topic (default {d.joint_states})",
    )
    p.add_argument(
        "--tilt-joint", default=d.tilt_joint, help=f"ROS 2 bags: the tilt joint's name (default {d.tilt_joint})"
    )
    p.add_argument(
        "--sonar-layout",
        choices=SONAR_LAYOUTS,
        default=d.sonar_layout,
        help="ROS 2 bags: ProjectedSonarImage data layout (default range_major)",
    )


def _max_clients(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}")
    return value


def _vehicle_source(text: str) -> str:
    """``--vehicle``, checked as the command line reads it (the text itself is kept)."""
    from core.io.live import parse_vehicle_address

    try:
        parse_vehicle_address(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("--vehicle: ")) from None
    return text


def _sonar_source(text: str) -> str:
    """``--sonar``, checked as the command line reads it (the text itself is kept)."""
    from core.io.live import parse_sonar_address

    try:
        parse_sonar_address(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("--sonar: ")) from None
    return text


def check_live_options(args) -> bool:
    """True when ``tiltscan console`` drives a live vehicle: ``--vehicle`` and ``--sonar``, both,
    at speed 1x and without ``--replay``; ValueError naming the option otherwise."""
    vehicle, sonar = getattr(args, "vehicle", None), getattr(args, "sonar", None)
    if vehicle is None and sonar is None:
        return False
    if vehicle is None or sonar is None:
        given, missing = ("--vehicle", "--sonar") if sonar is None else ("--sonar", "--vehicle")
        raise ValueError(
            f"{given}: a live vehicle needs {missing} too (--vehicle mavlink:URL --sonar oculus:HOST[:PORT])"
        )
    if getattr(args, "replay", None):
        raise ValueError("--replay: plays a recording; it does not go with --vehicle and --sonar")
    if SPEEDS[args.speed] != 1.0:
        raise ValueError(f"--speed {args.speed}: a live vehicle runs in real time (1x only)")
    return True


def _floats(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
    if not values or any(v < 0 for v in values):
        raise argparse.ArgumentTypeError(f"expected non-negative numbers, got {text!r}")
    return values


def _on_off(text: str) -> list[bool]:
    """``--registration``: ``on``, ``off``, or both (``on,off``: a row each, in that order)."""
    names = [v.strip() for v in text.split(",") if v.strip()]
    if not names or any(n not in ("on", "off") for n in names) or len(set(names)) != len(names):
        raise argparse.ArgumentTypeError(f"expected on, off or on,off, got {text!r}")
    return [n == "on" for n in names]


# options of `tiltscan run` and `tiltscan experiment` that set these fields: --set may not
FIELDS_WITH_OPTIONS = {
    "odometry.sigma_m": "--sigma",
    "odometry.noise": "--noise",
    "estimator.enabled": "--estimator",
    "planner.wall_budgets": "--budgets",
}


def _config_override(text: str) -> tuple[str, object]:
    """``--set SECTION.FIELD=VALUE``: the value read as TOML (``32``, ``true``, ``[1, 2]``,
    ``"text"``), or else taken as a string (``pybullet``)."""
    import tomllib

    path, eq, value = text.partition("=")
    path = path.strip()
    section, dot, name = path.partition(".")
    if not eq or not dot or not section or not name:
        raise argparse.ArgumentTypeError(f"expected SECTION.FIELD=VALUE, e.g. raycast.backend=pybullet, got {text!r}")
    if path in FIELDS_WITH_OPTIONS:
        raise argparse.ArgumentTypeError(f"{path}: has its own option, give {FIELDS_WITH_OPTIONS[path]} instead")
    try:
        parsed: object = tomllib.loads(f"value = {value.strip()}")["value"]
    except tomllib.TOMLDecodeError:
        parsed = value.strip()
    return path, parsed


def _overrides(args) -> dict[str, object]:
    """The ``--set`` options as ``{"section.field": value}`` (a later one for a field wins)."""
    return dict(getattr(args, "set", None) or [])


def _campaign_options(args, *, campaign: bool) -> dict:
    if not campaign:
        for flag, given in (
            ("--executor ray", args.executor != "process"),
            ("--address", args.address is not None),
            ("--out", args.out is not None),
            ("--resume", args.resume),
        ):
            if given:
                raise ValueError(f"{flag}: applies to a campaign (avoidance, or piers --layouts N)")
    if args.workers is not None and args.workers < 1:
        raise ValueError(f"--workers: must be >= 1, got {args.workers}")
    if args.address is not None and args.executor != "ray":
        raise ValueError("--address: names a Ray cluster; give --executor ray too")
    if args.resume and args.out is None:
        raise ValueError("--resume: reads the finished trials from --out FILE; give it")
    workers = args.workers if (args.workers is not None or args.address is not None) else 2
    return {
        "executor": args.executor,
        "workers": workers,
        "address": args.address,
        "out": args.out,
        "resume": args.resume,
        "overrides": _overrides(args),
    }


def _interrupted(result: dict, args) -> int:
    done = result["planned_trials"] - result["remaining_trials"]
    kept = (
        f"kept in {args.out}; rerun with --resume to run the other {result['remaining_trials']}"
        if args.out
        else "not kept (no --out FILE)"
    )
    print(
        f"tiltscan experiment: interrupted: {done} of {result['planned_trials']} trials done "
        f"({result['resumed_trials']} from --out, {len(result['crashed'])} crashed), {kept}",
        file=sys.stderr,
    )
    return 130


def _registration_option(args) -> list[bool] | None:
    """``--registration`` checked against the other options: it needs ``--noise dead_reckoning``
    (the white and drift tables are the paper's), and ``--set registration.enabled`` with it
    would say the same thing twice."""
    if args.registration is None:
        return None
    if args.noise != "dead_reckoning":
        raise ValueError(
            f"--registration: scan-to-map registration is measured with --noise dead_reckoning "
            f"(got --noise {args.noise or 'white'}: that table is the paper's)"
        )
    if "registration.enabled" in _overrides(args):
        raise ValueError("--set registration.enabled: --registration sets it; give one of them")
    return args.registration


def _cmd_experiment(args) -> int:
    from sim.scenario import load_scenario

    registration = _registration_option(args)
    if args.stations is not None and not (args.name == "piers" and args.layouts):
        raise ValueError("--stations: applies to piers --layouts N (a scenario says where it scans from)")
    if args.name == "avoidance":
        from sim.experiments.avoidance import run_avoidance, table_markdown

        if args.noise == "dead_reckoning" and args.sigma is not None:
            raise ValueError(
                "--sigma: has no meaning with --noise dead_reckoning (its error grows with the distance travelled, "
                "set by --set odometry.dr_*=...); leave it out"
            )
        load_scenario(args.scenario or "pool")  # a bad scenario fails here, before any worker starts
        result = run_avoidance(
            scenario=args.scenario or "pool",
            sigmas_m=args.sigma,
            registration=registration,
            noise=args.noise or "white",
            estimator=args.estimator != "off",
            budgets=args.budgets or "wall",
            trials=args.trials,
            seed=args.seed or 0,
            max_sim_s=args.max_sim_s,
            **_campaign_options(args, campaign=True),
        )
        if args.json:
            print(json.dumps(result, indent=2))
        if args.markdown or not args.json:
            print(table_markdown(result))
        return _interrupted(result, args) if result["interrupted"] else 0
    if args.name == "piers":
        from sim.experiments.piers import run_piers, run_random_layouts

        options = _campaign_options(args, campaign=bool(args.layouts))
        if args.sigma is not None:
            raise ValueError("--sigma: the piers experiment takes its noise from --noise and the scenario, not --sigma")
        if args.stations is not None:
            options["stations"] = args.stations
        if args.layouts and registration is not None:
            return _piers_layouts_by_registration(args, registration, options)
        if args.layouts:
            if args.noise is not None:
                options["noise"] = args.noise
            result = run_random_layouts(count=args.layouts, seed=args.seed or 0, progress=True, **options)
            crashed = "".join(
                f"\n  layout {c['layout']} (seed {c['seed']}) crashed: {c['error']}" for c in result["crashed"]
            )
            print(
                json.dumps(result, indent=2)
                if args.json
                else f"{len(result['layouts'])} layouts, worst error per layout: min {result['min_max_error_m']} m, "
                f"median {result['median_max_error_m']} m, max {result['max_error_m']} m "
                f"(target <= {result['target_max_error_m']} m, paper {result['paper_max_error_m']} m); piers found "
                f"{result['piers_found']}, median pier error {result['median_pier_error_m']} m, within 2 sigma: "
                f"diameter {result['coverage_2sigma']}, centre {result['center_coverage_2sigma']}{crashed}"
            )
            return _interrupted(result, args) if result["interrupted"] else 0
        from sim.experiments.campaign import apply_overrides

        scenario = load_scenario(args.scenario or "piers", seed=args.seed)
        config = apply_overrides(scenario.config(), options["overrides"])
        if args.noise is not None:
            config = config.updated({"odometry": {"noise": args.noise}}, source="--noise")
        if registration is not None:
            runs = []
            for enabled in registration:
                run = run_piers(
                    scenario,
                    seed=args.seed,
                    config=config.updated({"registration": {"enabled": enabled}}, source="--registration"),
                )
                runs.append({**run, "registration_enabled": enabled})
            if args.json:
                print(json.dumps({"noise": args.noise, "set": options["overrides"], "runs": runs}, indent=2))
            else:
                for run in runs:
                    print(
                        f"registration {'on' if run['registration_enabled'] else 'off'}: max error "
                        f"{run['max_error_m']} m, all found "
                        f"{run['all_found']}, final position error {run['final_position_error_m']} m"
                    )
            return 0
        result = run_piers(scenario, seed=args.seed, config=config)
        result["set"] = options["overrides"]
        if args.json:
            print(json.dumps(result, indent=2))
        else:
            for p in result["piers"]:
                sigma = "" if p["est_diameter_sigma_m"] is None else f" +- {p['est_diameter_sigma_m']}"
                print(
                    f"{p['name']:10s} diameter true {p['true_diameter_m']:.3f} m  est {p['est_diameter_m']}{sigma} m  "
                    f"error {p['error_m']} m"
                )
            for s in result["spacings"]:
                print(
                    f"{s['between'][0]} - {s['between'][1]}: true {s['true_m']:.3f} m  est {s['est_m']} m  error "
                    f"{s['error_m']} m"
                )
            print(
                f"max error {result['max_error_m']} m (paper: {result['paper_max_error_m']} m), "
                f"{result['cloud_points']} points"
            )
        return 0
    raise ValueError(f"experiment: unknown experiment {args.name!r}")


def _piers_layouts_by_registration(args, registration: list[bool], options: dict) -> int:
    """``piers --layouts N --registration on,off``: the same layouts and seeds, once per setting."""
    from sim.experiments.piers import run_random_layouts

    result = run_random_layouts(
        count=args.layouts, seed=args.seed or 0, progress=True, noise=args.noise, registration=registration, **options
    )
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        for row in result["rows"]:
            crashed = "".join(
                f"\n  layout {c['layout']} (seed {c['seed']}) crashed: {c['error']}" for c in row["crashed"]
            )
            print(
                f"registration {row['registration']}: {len(row['layouts'])} layouts, worst error per layout: "
                f"min {row['min_max_error_m']} m, median {row['median_max_error_m']} m, max {row['max_error_m']} m "
                f"(target <= {result['target_max_error_m']} m){_as_laid(row)}{crashed}"
            )
    return _interrupted(result, args) if result["interrupted"] else 0


def _as_laid(row: dict) -> str:
    """A registration row's worst errors on the maps as laid (before the pose graph re-laid them)."""
    laid = row.get("as_laid_max_error_m")
    return (
        ""
        if laid is None
        else f"; the maps as laid: min {laid['min']} m, median {laid['median']} m, max {laid['max']} m"
    )


def _cmd_bench(args) -> int:
    from sim.bench.table import PARTS, bench, table_text

    if args.which == "console":  # not part of "all": it needs chromium and runs for about 2 minutes
        from console.bench import bench_console

        quick = {"alone_s": 8.0, "tabs_s": 8.0, "churn_s": 8.0} if args.quick else {}
        print(json.dumps({"console": bench_console(**quick)}, indent=2))
        return 0
    if args.which == "live":  # not part of "all": real time, about 15 minutes (2 with --quick)
        from console.live_bench import bench_live

        quick = {"seeds": 1, "sigmas": (0.0,), "loss_trials": 1} if args.quick else {}
        print(json.dumps({"live": bench_live(**quick)}, indent=2))
        return 0
    result = bench(parts=PARTS if args.which == "all" else (args.which,), quick=args.quick)
    print(json.dumps(result, indent=2) if args.json else table_text(result))
    return 0


def _cmd_scenario(args) -> int:
    from sim.scenario import list_scenarios, load_scenario

    if args.action == "list":
        for name in list_scenarios():
            s = load_scenario(name)
            print(f"{name:10s} {len(s.obstacles)} obstacles, {'hold' if s.hold else f'{len(s.waypoints_m)} waypoints'}")
        return 0
    scenario = load_scenario(args.file, seed=args.seed)
    info = {
        "name": scenario.name,
        "source": scenario.source,
        "world_size_m": scenario.world_size_m,
        "floor_depth_m": scenario.floor_depth_m,
        "obstacles": len(scenario.obstacles),
        "waypoints": len(scenario.waypoints_m),
        "hold": scenario.hold,
        "config_overrides": scenario.config_overrides,
    }
    print(json.dumps(info, indent=2))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="tiltscan",
        description="3D sight, planning and control for an ROV from a tilting 2D forward-looking sonar.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    p = sub.add_parser("sim", help="run the simulator with the head sweeping, no autonomy; write fan images")
    p.add_argument("--scenario", required=True, help="a shipped scenario name (pool, piers, random) or a TOML file")
    p.add_argument("--seconds", type=float, default=10.0, help="simulated time [s] (default 10)")
    p.add_argument("--out", default=None, help="folder for a sample of the fan images (PNG)")
    p.add_argument("--images", type=int, default=12, help="how many images to write at most (default 12)")
    p.add_argument("--seed", type=int, default=None, help="seed of every random process (default: the scenario's)")
    p.add_argument(
        "--labels",
        action="store_true",
        help="a labelled set: a mask per image in OUT/masks/ (same name; pixel = class id: 0 background, 1 wall, "
        "2 object) and the fan geometry in OUT/fan.json",
    )
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.set_defaults(func=_cmd_sim)

    p = sub.add_parser(
        "frontier", help="extract the frontier (Algorithm 1) from a fan image file; print points, draw an overlay"
    )
    p.add_argument("image", help="a fan image (PNG or JPEG; apex at the bottom centre) or an Oculus ping file")
    p.add_argument(
        "--range-m", type=float, default=None, help="the sonar range the image spans [m] (an Oculus file: its own)"
    )
    p.add_argument(
        "--hfov-deg", type=float, default=None, help="the horizontal aperture [deg] (an Oculus file: its own)"
    )
    p.add_argument("--ping", type=int, default=0, help="an Oculus file: which ping (default 0)")
    p.add_argument(
        "--threshold",
        type=int,
        default=None,
        help="I_th (threshold mode, default 180) or the detection floor (other modes)",
    )
    p.add_argument("--mode", choices=FRONTIER_MODES, default="threshold")
    add_fan_geometry_arguments(p)
    p.add_argument("--out", default=None, help="write an overlay PNG of the points on the image")
    p.add_argument("--json", action="store_true", help="print the points as JSON")
    p.set_defaults(func=_cmd_frontier)

    p = sub.add_parser(
        "frontier-eval",
        help="score frontier detection against labelled masks (per ray: the first labelled pixel); JSON, overlays",
    )
    p.add_argument("images_dir", help="a folder of fan images (PNG/JPEG; apex at the bottom centre unless --geometry)")
    p.add_argument("masks_dir", help="a folder of masks with the images' file stems (pixel = class id, 0 = none)")
    p.add_argument("--mode", choices=FRONTIER_MODES, default="robust", help="detection mode (default robust)")
    p.add_argument(
        "--set",
        action="append",
        type=_config_override,
        metavar="frontier.FIELD=VALUE",
        help="change one FrontierConfig field of the mode (repeatable)",
    )
    p.add_argument("--range-m", type=float, default=None, help="R_max [m] (default: IMAGES_DIR/fan.json)")
    p.add_argument("--hfov-deg", type=float, default=None, help="horizontal aperture [deg] (default: fan.json)")
    add_fan_geometry_arguments(p, polar=False)
    p.add_argument("--tolerance-pct", type=float, default=3.0, help="match tolerance [%% of R_max] (default 3)")
    p.add_argument("--out", default=None, help="a folder for one overlay PNG per image")
    p.add_argument("--json", action="store_true", help="print the whole result as JSON")
    p.set_defaults(func=_cmd_frontier_eval)

    p = sub.add_parser("run", help="fly one closed-loop mission headless and print its outcome")
    p.add_argument("--scenario", required=True, help="scenario name or TOML file")
    p.add_argument(
        "--sigma", type=float, default=None, help="odometry noise std on x and y [m] (default: the scenario's)"
    )
    p.add_argument("--noise", choices=ODOMETRY_NOISES, default=None)
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--estimator", choices=("on", "off"), default=None, help="the Kalman filter as the pose source")
    p.add_argument(
        "--budgets",
        choices=BUDGETS,
        default=None,
        help="planner budgets: wall time as live (default), or work only (the result depends on the seed alone)",
    )
    p.add_argument("--max-sim-s", type=float, default=300.0, help="time limit of the mission [s]")
    _add_set_option(p, what="the mission's config")
    p.add_argument(
        "--vehicle",
        default=None,
        metavar="mavlink:URL",
        help="fly a live vehicle (ArduSub) instead of the simulator, e.g. mavlink:udpin:0.0.0.0:14550",
    )
    p.add_argument(
        "--sonar", default=None, metavar="oculus:HOST[:PORT]", help="the live vehicle's Oculus sonar (port 52100)"
    )
    p.add_argument(
        "--truth-report",
        default=None,
        metavar="FILE.json",
        help="a live run against tiltscan emulate: its --report file, which scores the run by the true pose",
    )
    p.add_argument("--plots", default=None, help="write the paper's figures (PNG) into this folder")
    p.add_argument(
        "--record", default=None, metavar="FILE.mcap", help="record every message of the run to this MCAP file"
    )
    p.add_argument(
        "--record-compression", choices=COMPRESSIONS, default="zstd", help="chunk compression (default zstd)"
    )
    p.add_argument(
        "--fsync",
        action="store_true",
        help="force each closed chunk of the recording to the disk (survives a power cut)",
    )
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_run)

    p = sub.add_parser(
        "emulate",
        help="the simulator as a live ROV: ArduSub's MAVLink and an Oculus sonar on real sockets, in real time",
    )
    p.add_argument("--scenario", default="pool", help="scenario name or TOML file (default pool)")
    p.add_argument(
        "--mavlink",
        default="udpout:127.0.0.1:14550",
        help="where the autopilot's MAVLink goes, as pymavlink writes it (default udpout:127.0.0.1:14550, as BlueOS "
        "sends to its topside)",
    )
    p.add_argument("--oculus-host", default="127.0.0.1", help="the sonar's address to listen on (default 127.0.0.1)")
    p.add_argument("--oculus-port", type=int, default=52100, help="the sonar's TCP port (default 52100; 0: any free)")
    p.add_argument(
        "--status-port", type=int, default=52102, help="the sonar's UDP status broadcast port (default 52102; 0: off)"
    )
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--sigma", type=float, default=None, help="odometry noise std on x and y [m] (the DVL's error)")
    p.add_argument("--noise", choices=ODOMETRY_NOISES, default=None)
    p.add_argument("--no-position", action="store_true", help="no position estimate (no DVL): no LOCAL_POSITION_NED")
    p.add_argument("--seconds", type=float, default=None, help="stop after this long (default: until Ctrl-C)")
    p.add_argument(
        "--raycast",
        choices=RAYCAST_BACKENDS,
        default="embree",
        help="the sonar's ray-cast backend (default embree: the same hits as pybullet, fast enough for real time)",
    )
    p.add_argument("--report", default=None, help="rewrite the truth report (JSON) to this file every second")
    p.add_argument("--json", action="store_true", help="print the truth report as JSON on exit")
    p.set_defaults(func=_cmd_emulate)

    p = sub.add_parser(
        "console", help="the operator console in the browser: live sonar, 3D cloud, plans, thrusters, live tuning"
    )
    p.add_argument("--scenario", default="pool", help="scenario name or TOML file (default pool)")
    p.add_argument(
        "--host", default="127.0.0.1", help="address to bind (default 127.0.0.1; any other needs a passcode)"
    )
    p.add_argument(
        "--port", type=int, default=8080, help="port (default 8080; in use: an error; 0: any free port, printed)"
    )
    secret = p.add_mutually_exclusive_group()
    secret.add_argument(
        "--passcode-file",
        default=None,
        metavar="FILE",
        help="unlocks the pilot role: the first line of FILE (keep it chmod 600); at least 8 characters. "
        "Default: the TILTSCAN_PASSCODE environment variable; neither: no passcode (loopback only)",
    )
    secret.add_argument(
        "--passcode",
        default=None,
        help="the passcode itself, on the command line, where every user of the machine sees it (ps): "
        "prefer --passcode-file or TILTSCAN_PASSCODE",
    )
    p.add_argument("--tls-cert", default=None, metavar="FILE", help="serve HTTPS/WSS with this PEM certificate")
    p.add_argument("--tls-key", default=None, metavar="FILE", help="the certificate's PEM private key")
    p.add_argument(
        "--insecure",
        action="store_true",
        help="allow a passcode over plain HTTP off loopback (it then crosses the network in clear text)",
    )
    p.add_argument(
        "--allow-origin",
        action="append",
        default=[],
        metavar="ORIGIN",
        help="also let pages of this origin (scheme://host[:port]) and this host name in; repeatable "
        "(default: only the console's own page)",
    )
    p.add_argument(
        "--lod-radius-m",
        type=float,
        default=LOD_DEFAULTS.full_radius_m,
        metavar="M",
        help="the 3D view draws the cloud whole within M metres of the vehicle and voxel-thinned beyond "
        f"(default {LOD_DEFAULTS.full_radius_m:g}; inf: whole everywhere; the View folder changes it)",
    )
    p.add_argument(
        "--lod-voxel-m",
        type=float,
        default=LOD_DEFAULTS.voxel_m,
        metavar="M",
        help=f"beyond that radius, one point of the map per voxel of M metres (default {LOD_DEFAULTS.voxel_m:g})",
    )
    p.add_argument(
        "--max-clients",
        type=_max_clients,
        default=DEFAULT_MAX_CLIENTS,
        metavar="N",
        help=f"serve at most N browser tabs or other connections at once; one more is told the console is "
        f"full and retries (default {DEFAULT_MAX_CLIENTS})",
    )
    p.add_argument(
        "--speed", choices=tuple(SPEEDS), default=DEFAULT_SPEED, help=f"starting speed (default {DEFAULT_SPEED})"
    )
    p.add_argument(
        "--seconds", type=float, default=None, help="stop after this many seconds of wall time (default: until Ctrl-C)"
    )
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--stats-json", default=None, help="write loop tick times and view counts as JSON here on exit")
    p.add_argument(
        "--fsync",
        action="store_true",
        help="recordings started in the console force each closed chunk to the disk (a toggle in Recording too)",
    )
    p.add_argument(
        "--replay",
        default=None,
        metavar="FILE.mcap",
        help="play a recording or a ROS 2 bag in the console, with a timeline, instead of the simulator",
    )
    p.add_argument(
        "--workspace",
        default="out",
        metavar="DIR",
        help="the folder the pilot's files are read from and written to (configs, scenarios, recordings); "
        "names given in the console are relative to it and may not lead outside it (default out, made if missing)",
    )
    p.add_argument(
        "--vehicle",
        type=_vehicle_source,
        default=None,
        metavar="mavlink:URL",
        help="drive a live ArduSub vehicle over MAVLink instead of the simulator: a pymavlink URL, "
        "udpin:HOST:PORT (listen; BlueOS sends to the topside's 14550), udpout:HOST:PORT, tcp:HOST:PORT "
        "or tcpin:HOST:PORT, e.g. mavlink:udpin:0.0.0.0:14550; needs --sonar",
    )
    p.add_argument(
        "--sonar",
        type=_sonar_source,
        default=None,
        metavar="oculus:HOST[:PORT]",
        help="with --vehicle: the Oculus sonar's address and TCP data port (default 52100), e.g. oculus:192.168.2.10",
    )
    _add_ros_topic_options(p)
    p.set_defaults(func=_cmd_console)

    p = sub.add_parser(
        "replay", help="play a recording or a ROS 2 bag (MCAP) through the autonomy headless; print what it rebuilt"
    )
    p.add_argument("file", help="a tiltscan recording (.mcap) or a ROS 2 bag (directory or .mcap)")
    p.add_argument("--config", default=None, help="a TOML config to use instead of the recorded one")
    p.add_argument("--max-s", type=float, default=None, help="replay at most this many seconds of the file")
    _add_ros_topic_options(p)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_replay)

    p = sub.add_parser(
        "recording",
        help="check a recording (content, completeness, damage), export it as a ROS 2 bag, or import a live "
        "dive's raw streams (NAME.oculus and NAME.tlog) as a recording",
    )
    p.add_argument("action", choices=("check", "export", "import"))
    p.add_argument("file", help="an MCAP file (import: the dive's Oculus log, NAME.oculus)")
    p.add_argument("--tlog", default=None, help="import: the dive's MAVLink log (default NAME.tlog beside it)")
    p.add_argument("--out", default=None, help="import: the recording to write (default NAME.imported.mcap)")
    p.add_argument(
        "--config", default=None, help="import: the dive's config TOML (the mount's range, the sonar's aperture)"
    )
    p.add_argument("--ros2", default=None, metavar="DIR", help="export: the new ROS 2 bag directory")
    p.add_argument(
        "--sonar-as",
        choices=EXPORT_SONAR_AS,
        default="image",
        help="export: sonar as marine_acoustic_msgs/ProjectedSonarImage (needs polar images) or sensor_msgs/Image",
    )
    _add_ros_topic_options(p)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_recording)

    p = sub.add_parser(
        "experiment", help="run one of the paper's experiments headless (avoidance: Table 6; piers: Table 2)"
    )
    p.add_argument("name", choices=("avoidance", "piers"))
    p.add_argument(
        "--sigma",
        type=_floats,
        default=None,
        help="avoidance: noise levels, e.g. 0,0.25,0.5 (default; not with --noise dead_reckoning)",
    )
    p.add_argument(
        "--noise",
        choices=ODOMETRY_NOISES,
        default=None,
        help="odometry noise model (default white; piers: the scenario's); dead_reckoning: the error grows with the "
        "distance travelled",
    )
    p.add_argument(
        "--registration",
        type=_on_off,
        default=None,
        metavar="on|off|on,off",
        help="with --noise dead_reckoning: scan-to-map registration on, off, or both (a row each, same seeds)",
    )
    p.add_argument("--estimator", choices=("on", "off"), default="on")
    p.add_argument(
        "--budgets",
        choices=BUDGETS,
        default=None,
        help="avoidance: planner budgets, wall time as live (default) or work only (the table depends on the seeds "
        "alone)",
    )
    p.add_argument("--trials", type=int, default=10)
    p.add_argument(
        "--executor",
        choices=EXECUTORS,
        default="process",
        help="where the trials run: worker processes (default), or Ray (a local instance, or a cluster with "
        "--address; needs pip install 'tiltscan[ray]')",
    )
    p.add_argument(
        "--address",
        default=None,
        metavar="auto|HOST:PORT",
        help="--executor ray: a running Ray cluster, found by Ray's rules (auto) or its head's address; without "
        "it, a local Ray instance is started",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help="trials at a time: worker processes, or the local Ray instance's CPUs (default 2); with --address, "
        "at most this many in flight (default: the cluster's CPUs decide)",
    )
    p.add_argument("--max-sim-s", type=float, default=300.0)
    p.add_argument("--markdown", action="store_true", help="avoidance: print the table as Markdown")
    p.add_argument(
        "--out",
        default=None,
        help="write every finished trial as a JSON line, as it finishes (avoidance, piers --layouts)",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="read --out first and run only the trials not in it (the table covers all); a file from other "
        "options is an error naming the field",
    )
    _add_set_option(p, what="every trial's config")
    p.add_argument("--scenario", default=None, help="scenario name or TOML file (default: the experiment's own)")
    p.add_argument(
        "--layouts",
        type=int,
        default=0,
        help="piers: measure this many random layouts instead (2-5 piers, 1-3 m, 4-9 m apart)",
    )
    p.add_argument(
        "--stations",
        choices=("abeam", "one"),
        default=None,
        help="piers --layouts: scan from a station abeam of every pier (default), or from one station only "
        "(the layouts then all lie within the sonar's range of it)",
    )
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_experiment)

    p = sub.add_parser("bench", help="time the stages, each beside its reference, min/median/max")
    p.add_argument(
        "which",
        nargs="?",
        choices=(*BENCH_PARTS, "console", "live", "all"),
        default="all",
        help="one part (loop = the closed-loop realtime factor of the pool mission; console = the console "
        "loop with 1 and 3 browser tabs at the cloud's level of detail and at full detail, a new tab's first "
        "complete view (time, bytes), under connection churn, and what 200 connect/drop cycles leave "
        "behind; live = the pool mission through the live link against the emulator, in real time, with "
        "latency, control rate, link loss and reconnection; neither is part of all), or all",
    )
    p.add_argument("--quick", action="store_true", help="fewer repeats and sizes (a smoke run)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_bench)

    p = sub.add_parser("scenario", help="list the shipped scenarios, or check a scenario file")
    p.add_argument("action", choices=("list", "check"))
    p.add_argument("file", nargs="?", help="scenario name or TOML file (check)")
    p.add_argument("--seed", type=int, default=None)
    p.set_defaults(func=_cmd_scenario)
    _add_logging_options(parser, top=True)
    for command in sub.choices.values():
        _add_logging_options(command, top=False)
    return parser


def _add_set_option(p: argparse.ArgumentParser, *, what: str) -> None:
    p.add_argument(
        "--set",
        action="append",
        type=_config_override,
        default=[],
        metavar="SECTION.FIELD=VALUE",
        help=f"override one field of {what} (repeatable), the value read as TOML or else as a string, e.g. "
        "--set raycast.backend=pybullet --set raycast.elevation_rays=32",
    )


def _add_logging_options(p: argparse.ArgumentParser, *, top: bool) -> None:
    """``-v`` and ``--log-file``, before or after the command's name (``tiltscan -v run`` or
    ``tiltscan run -v``): only the top level gives defaults, so a command's own copy does not
    overwrite what was given before it."""
    p.add_argument(
        "-v",
        "--verbose",
        action="count",
        default=0 if top else argparse.SUPPRESS,
        help="more log output on stderr: -v for info, -vv for debug (default: warnings and errors)",
    )
    p.add_argument(
        "--log-file",
        metavar="PATH",
        default=None if top else argparse.SUPPRESS,
        help="also append the log, at debug level, to PATH",
    )


def configure_logging(*, verbosity: int = 0, log_file: str | Path | None = None) -> None:
    """Set up the ``logging`` handlers for one command: stderr at warning (``verbosity`` 0), info
    (1) or debug (2+), and ``log_file`` at debug. The library modules only create loggers."""
    root = logging.getLogger()
    for handler in list(root.handlers):
        root.removeHandler(handler)
        handler.close()
    level = logging.WARNING if verbosity <= 0 else logging.INFO if verbosity == 1 else logging.DEBUG
    stderr = logging.StreamHandler(sys.stderr)
    stderr.setLevel(level)
    stderr.setFormatter(logging.Formatter(LOG_FORMAT))
    root.addHandler(stderr)
    lowest = level
    if log_file is not None:
        path = Path(log_file)
        try:
            handler = logging.FileHandler(path, encoding="utf-8")
        except OSError as exc:
            raise ValueError(f"--log-file: cannot open {path}: {exc.strerror or exc}") from exc
        handler.setLevel(logging.DEBUG)
        handler.setFormatter(logging.Formatter(LOG_FORMAT))
        root.addHandler(handler)
        lowest = logging.DEBUG
    root.setLevel(lowest)
    for noisy in ("websockets", "asyncio", "matplotlib", "PIL"):
        logging.getLogger(noisy).setLevel(max(lowest, logging.INFO))


def main(argv: list[str] | None = None) -> int:
    from core.config import ConfigError
    from sim.scenario import ScenarioError

    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    if args.command == "scenario" and args.action == "check" and not args.file:
        parser.error("scenario check: give a scenario name or file")
    if getattr(args, "seconds", 1.0) is not None and getattr(args, "seconds", 1.0) <= 0:
        parser.error(f"--seconds: must be > 0, got {args.seconds}")
    try:
        configure_logging(verbosity=args.verbose, log_file=args.log_file)
    except ValueError as exc:
        parser.error(str(exc))
    logger.debug("tiltscan %s: %s", args.command, {k: v for k, v in vars(args).items() if k != "func"})
    try:
        return args.func(args)
    except (ScenarioError, ConfigError, ValueError) as exc:
        logger.debug("tiltscan %s failed", args.command, exc_info=True)
        print(f"tiltscan {args.command}: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
