"""`mavrl calibrate camera|hover-thrust|check`: camera intrinsics from the RealSense, hover thrust from a flight log,
physical sanity of a calibration file (the math lives in mavrl_deploy/calibrate.py)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("calibrate", help="camera intrinsics from the device, hover thrust from a log, check a file",
                       description="Calibration tools for a real drone: read the depth camera's intrinsics, fit "
                                   "the hover thrust from a logged flight, check a calibration file's physics.")
    s = p.add_subparsers(dest="calibrate_cmd", required=True, metavar="{camera,hover-thrust,check}")
    c = s.add_parser("camera", help="read the RealSense depth intrinsics; compare with or write the [camera] table",
                     description="Reads depth intrinsics (fx, fy, cx, cy) and depth scale of the configured mode "
                                 "(camera.width_px x height_px @ fps_hz; default 848x480@30) from the device. With "
                                 "--config, compares them with the file's [camera] table (exit 1 on a mismatch) "
                                 "or, with --write, writes them into it.")
    c.add_argument("--serial", default=None, help="RealSense serial number (default: the file's camera.serial, "
                                                  "else the first device)")
    c.add_argument("--config", default=None, help="calibration TOML file whose [camera] table to check or write")
    c.add_argument("--write", action="store_true", help="write the device's values into --config")
    c.set_defaults(func=_camera)
    h = s.add_parser("hover-thrust", help="fit hover thrust (and the thrust curve) from a flight log",
                     description="Fits normalised hover thrust, and a quadratic thrust curve where the flown thrust "
                                 "range supports one, from /setpoint thrust commands and /telemetry vertical "
                                 "acceleration of an MCAP flight log (fly, dry-run).")
    h.add_argument("--log", required=True, help="MCAP flight log (e.g. logs/flight-....mcap)")
    h.add_argument("--config", default=None, help="calibration file: motor time constant, and compare its hover_thrust")
    h.add_argument("--plot", default=None, help="write a PNG of the fit here")
    h.set_defaults(func=_hover)
    k = s.add_parser("check", help="schema + physical sanity of a calibration file; exit 1 on errors",
                     description="Validates FILE against the schema, then its physics: thrust curve vs hover "
                                 "thrust and thrust-to-weight, tilt and rate limits vs the policy's actions, camera "
                                 "field of view vs the model's 70 deg training view. One line per problem.")
    k.add_argument("file", help="calibration TOML file")
    k.set_defaults(func=_check)


def camera_command(serial: str | None, config: str | None, write: bool,
                   find_devices: Callable[[], Sequence] | None = None) -> int:
    """`mavrl calibrate camera`; `find_devices` lets tests pass rs.software_device objects."""
    from mavrl_deploy.calibrate import camera_values, compare_camera, update_toml_section
    from mavrl_deploy.config import CameraConfig, load_config
    from mavrl_deploy.sensors.realsense import RealsenseError, find_device, list_devices, read_device_calibration

    if write and not config:
        print("mavrl calibrate camera: --write needs --config FILE", file=sys.stderr)
        return 2
    cfg = load_config(config) if config else None
    cam = cfg.camera if cfg is not None else CameraConfig()
    want = cam.serial if serial is None else serial
    try:
        devices = (find_devices or list_devices)()
        dev = find_device(want, devices)
        if dev is None:
            print(f"mavrl calibrate camera: no RealSense {'with serial ' + repr(want) if want else 'found'} "
                  f"({len(devices)} device(s) connected); check the USB cable (USB 3) and `rs-enumerate-devices`",
                  file=sys.stderr)
            return 1
        calib = read_device_calibration(dev, cam)
    except RealsenseError as exc:
        print(f"mavrl calibrate camera: {exc}", file=sys.stderr)
        return 1
    values = camera_values(calib.intrinsics, calib.fps_hz, calib.serial)
    print(f"device: {calib.name or 'RealSense'} serial {calib.serial} firmware {calib.firmware or '?'} "
          f"depth_scale_m={calib.depth_scale_m:.6g} hfov_deg={calib.intrinsics.hfov_deg:.2f} "
          f"vfov_deg={calib.intrinsics.vfov_deg:.2f}")
    if abs(calib.depth_scale_m - 0.001) > 1e-6:
        print(f"note: depth_scale_m = {calib.depth_scale_m:.6g}; frames are converted to millimetres")
    if cfg is None:
        print("[camera]")
        for key, v in values.items():
            print(f"{key} = {v!r}" if not isinstance(v, str) else f'{key} = "{v}"')
        return 0
    if write:
        path = Path(config)
        text = update_toml_section(path.read_text(encoding="utf-8"), "camera", values)
        tmp = path.with_name(path.name + ".new")
        tmp.write_text(text, encoding="utf-8")
        try:
            new = load_config(tmp)   # never leave a file that does not load
        except Exception:
            tmp.unlink()
            raise
        tmp.replace(path)
        print(f"{config}: wrote [camera] " + ", ".join(f"{k}={getattr(new.camera, k)}" for k in values))
        return 0
    problems = compare_camera(cam, values)
    for p in problems:
        print(f"{config}: {p}")
    if problems:
        print(f"{config}: [camera] does not match the device; rerun with --write to update it")
        return 1
    print(f"{config}: [camera] matches the device")
    return 0


def _camera(args: argparse.Namespace) -> int:
    return camera_command(args.serial, args.config, args.write)


def _hover(args: argparse.Namespace) -> int:
    from mavrl_deploy.calibrate import (
        CalibrationError,
        airframe_values,
        fit_hover_thrust,
        fit_problems,
        hover_samples_from_log,
        plot_hover_fit,
    )
    from mavrl_deploy.config import AirframeConfig, load_drone_config
    from mavrl_deploy.flightlog.format import FlightLogError

    cfg = load_drone_config(args.config) if args.config else None
    af = cfg.airframe if cfg is not None else AirframeConfig()
    if args.plot:
        problem = _plot_problem(args.plot, args.log)
        if problem:
            print(f"mavrl calibrate hover-thrust: --plot {args.plot}: {problem}", file=sys.stderr)
            return 1
    try:
        samples = hover_samples_from_log(args.log, af.motor_time_constant_s)
        fit = fit_hover_thrust(samples)
    except (CalibrationError, FlightLogError) as exc:
        print(f"mavrl calibrate hover-thrust: {exc}", file=sys.stderr)
        return 1
    print(fit.describe())
    problems = fit_problems(fit)
    if problems:
        for problem in problems:
            print(f"mavrl calibrate hover-thrust: {args.log}: impossible fit: {problem}", file=sys.stderr)
        print(f"mavrl calibrate hover-thrust: {args.log}: not written as [airframe] values; fly a hover with climbs "
              "and descents and check the log's thrust and velocity", file=sys.stderr)
        return 1
    if fit.model == "linear":
        print("thrust curve: linear (the flown thrust range or the data do not support a curvature); "
              "thrust_to_weight not determined")
    if cfg is not None:
        d = fit.hover_thrust - af.hover_thrust
        print(f"{args.config}: airframe.hover_thrust = {af.hover_thrust} ({d:+.4f}, {100 * d / af.hover_thrust:+.1f}%)")
    print("[airframe]")
    for k, v in airframe_values(fit).items():
        print(f"{k} = {v}")
    if args.plot:
        print(f"plot: {plot_hover_fit(samples, fit, args.plot)}")
    return 0


_PLOT_SUFFIXES = (".png", ".pdf", ".svg")


def _plot_problem(plot: str, log: str) -> str | None:
    """Why the fit cannot be drawn to `plot` (None if it can): never over the log, an image type, an existing folder."""
    import os

    path = Path(plot)
    try:
        if path.exists() and os.path.samefile(path, log):
            return "is the flight log being read"
    except OSError:
        pass
    if path.suffix.lower() not in _PLOT_SUFFIXES:
        return f"expected an image file name ending in {', '.join(_PLOT_SUFFIXES)}"
    if not path.parent.is_dir():
        return f"the folder {path.parent} does not exist"
    return None


def _check(args: argparse.Namespace) -> int:
    from mavrl_deploy.calibrate import check_file

    cfg, findings = check_file(args.file)
    for f in findings:
        print(f"{args.file}: {f}")
    errors = sum(f.level == "error" for f in findings)
    warnings = len(findings) - errors
    if errors:
        print(f"{args.file}: {errors} error(s), {warnings} warning(s)")
        return 1
    print(f"{args.file}: ok ({cfg.name}; {warnings} warning(s))")
    return 0
