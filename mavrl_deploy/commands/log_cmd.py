"""`mavrl log info|export|report FILE`: inspect an MCAP flight log (even a truncated or damaged one), or write its report."""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import tempfile


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("log", help="inspect or export an MCAP flight log (also truncated or damaged ones)",
                       description="Read an MCAP flight log written by `mavrl fly` / `mavrl dry-run` record by "
                                   "record, so a log cut by a crash or damaged on disk still gives what is intact.")
    s = p.add_subparsers(dest="log_cmd", required=True, metavar="{info,export,report}")
    i = s.add_parser("info", help="topics, message counts, duration, metadata and any damage")
    i.add_argument("file", help="an .mcap flight log")
    i.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    i.set_defaults(func=_info)
    e = s.add_parser("export", help="write topics as JSON lines, or the depth frames as a .npz")
    e.add_argument("file", help="an .mcap flight log")
    e.add_argument("--topic", action="append", default=None,
                   help="topic to export as JSON lines (repeatable; default: every non-image topic)")
    e.add_argument("--out", default="-", help="JSON-lines output file (default: stdout)")
    e.add_argument("--depth-npz", default=None, metavar="FILE",
                   help="also write the sensor depth frames: depth_mm (N,H,W) uint16, stamp_s, seq, intrinsics")
    e.set_defaults(func=_export)
    r = s.add_parser("report", help="one self-contained HTML page for the pilot: outcome, path, tracking, timing, events",
                     description="Write the after-flight report: summary, the path from above (over the obstacle map "
                                 "when the log holds the world), altitude, attitude and rate tracking, thrust, the "
                                 "policy's action vs the MPC's command, MPC solve times, loop timing, and every "
                                 "supervisor event with the depth frame the network saw. Opens in any browser, offline.")
    r.add_argument("file", help="an .mcap flight log")
    r.add_argument("--out", default=None, metavar="FILE.html", help="where to write it (default: the log's name, .html)")
    r.set_defaults(func=_report)


_IMAGE_TOPICS = ("/depth", "/depth/input", "/reconstruction")


def _printable(text) -> str:
    """A log's own strings as a terminal shows them harmlessly: control characters escaped, not sent raw."""
    import unicodedata

    return "".join(c if unicodedata.category(c) not in ("Cc", "Cf", "Zl", "Zp") else repr(c)[1:-1]
                   for c in str(text))


def _open(path: str):
    from mavrl_deploy.flightlog.format import FlightLogError
    from mavrl_deploy.flightlog.reader import FlightLogReader

    try:
        return FlightLogReader(path)
    except FlightLogError as exc:
        print(f"mavrl log: {exc}", file=sys.stderr)
        return None


def _info(args: argparse.Namespace) -> int:
    reader = _open(args.file)
    if reader is None:
        return 1
    with reader:
        s = reader.summary()
    if args.json:
        def finite(x: float) -> float | None:
            return x if x == x and abs(x) != float("inf") else None

        print(json.dumps({"path": str(s.path), "size_bytes": s.size_bytes, "topics": s.topics, "start_s": finite(s.start_s),
                          "end_s": finite(s.end_s), "duration_s": s.duration_s, "complete": s.complete,
                          "metadata": s.metadata, "problems": [str(p) for p in s.problems]}))
        return 0
    print(f"{s.path}: {s.size_bytes} bytes, {sum(s.topics.values())} messages over {s.duration_s:.2f} s "
          f"({'complete' if s.complete else 'INCOMPLETE'})")
    for name, meta in s.metadata.items():
        print(f"  metadata {_printable(name)}: " + ", ".join(f"{_printable(k)}={_printable(v)}"
                                                         for k, v in sorted(meta.items())))
    for topic in sorted(s.topics):
        print(f"  {_printable(topic):22s} {s.topics[topic]:8d}")
    for problem in s.problems:
        print(f"  problem: {problem}")
    return 0


def _output_problem(flag: str, out: str, log: str) -> str | None:
    """Why `out` cannot be written by export (None if it can): never the log itself, and its folder must exist."""
    from pathlib import Path

    path = Path(out)
    try:
        same = path.exists() and os.path.samefile(path, log)
    except OSError:
        same = False
    if same or path.resolve() == Path(log).resolve():
        return f"{flag} {out} is the flight log being read; choose another file"
    if path.is_dir():
        return f"{flag} {out} is a folder; give a file name"
    if not path.parent.is_dir():
        return f"{flag} {out}: the folder {path.parent} does not exist"
    return None


def _replace_atomically(final: str, write) -> None:
    """write(binary file) into a temporary file beside `final`, then rename it over `final`: a failed or
    interrupted export leaves any previous file as it was."""
    from pathlib import Path

    target = Path(final)
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".part")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644 & ~_umask())
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _export(args: argparse.Namespace) -> int:
    outputs = [("--out", args.out)] if args.out != "-" else []
    outputs += [("--depth-npz", args.depth_npz)] if args.depth_npz else []
    for flag, out in outputs:
        problem = _output_problem(flag, out, args.file)
        if problem:
            print(f"mavrl log export: {problem}", file=sys.stderr)
            return 1
    if len(outputs) == 2 and os.path.abspath(args.out) == os.path.abspath(args.depth_npz):
        print(f"mavrl log export: --out and --depth-npz are the same file {args.out}", file=sys.stderr)
        return 1
    reader = _open(args.file)
    if reader is None:
        return 1
    import numpy as np

    with reader:
        present = reader.summary().topics
        topics = args.topic
        if topics is None:
            topics = [t for t in present if t not in _IMAGE_TOPICS]
        else:
            absent = [t for t in topics if t not in present]
            if absent:
                print(f"mavrl log export: {args.file}: no topic " + ", ".join(repr(t) for t in absent)
                      + " in this log; it has " + (", ".join(sorted(present)) or "no messages"), file=sys.stderr)
                return 1
        n = 0

        def write_lines(f) -> None:
            nonlocal n
            for m in reader.messages(topics):
                f.write((json.dumps({"topic": m.topic, "log_time_s": m.log_time_s, "publish_time_s": m.publish_time_s,
                                     "payload": m.payload}) + "\n").encode("utf-8"))
                n += 1

        try:
            if args.out == "-":
                write_lines(sys.stdout.buffer)
                sys.stdout.flush()
            else:
                _replace_atomically(args.out, write_lines)
        except BrokenPipeError:
            raise                   # stdout's reader went away: cli.main ends quietly
        except OSError as exc:
            print(f"mavrl log export: --out {args.out}: {exc.strerror or exc}", file=sys.stderr)
            return 1
        problems = list(reader.problems)
        if args.depth_npz:
            frames = list(reader.depth_frames())
            problems += [p for p in reader.problems if p not in problems]
            if frames:
                shapes = {f.depth_mm.shape for f in frames}
                if len(shapes) > 1:
                    print(f"mavrl log: depth frames have several sizes {sorted(shapes)}; writing the first size only",
                          file=sys.stderr)
                first = frames[0].depth_mm.shape
                frames = [f for f in frames if f.depth_mm.shape == first]
                k = frames[0].intrinsics
                arrays = {"depth_mm": np.stack([f.depth_mm for f in frames]),
                          "stamp_s": np.array([f.stamp_s for f in frames]), "seq": np.array([f.seq for f in frames]),
                          "intrinsics": np.array([k.width_px, k.height_px, k.fx_px, k.fy_px, k.cx_px, k.cy_px])}
                try:
                    _replace_atomically(args.depth_npz, lambda f: np.savez_compressed(f, **arrays))
                except OSError as exc:
                    print(f"mavrl log export: --depth-npz {args.depth_npz}: {exc.strerror or exc}", file=sys.stderr)
                    return 1
            print(f"mavrl log: {len(frames)} depth frame(s) -> {args.depth_npz}", file=sys.stderr)
    print(f"mavrl log: {n} message(s) from {len(topics)} topic(s)", file=sys.stderr)
    for problem in problems:
        print(f"mavrl log: {args.file}: {problem}", file=sys.stderr)
    return 0


def _report(args: argparse.Namespace) -> int:
    from mavrl_deploy.flightlog.format import FlightLogError
    from mavrl_deploy.report.page import ReportError, write_report

    try:
        rep = write_report(args.file, args.out)
    except (FlightLogError, ReportError) as exc:
        print(f"mavrl log report: {exc}", file=sys.stderr)
        return 1
    s = rep.summary
    print(f"{rep.path}: {s.outcome} ({s.reason}); mission time {s.mission_time_s:.1f} s, path {s.path_m:.1f} m, "
          f"{len(s.failsafes)} failsafe/fault events")
    return 0
