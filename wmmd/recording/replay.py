"""``wmmd replay FILE.mcap``: the recorded cycles fed to the controller again, offline.

With the recorded controller (the default) and its recorded start state, every answer is
compared bit for bit with the one recorded; on the same machine and numeric libraries (BLAS
pinned to one thread, as ``wmmd`` pins it) they are identical, and the replay says where
not, with the largest difference. With ``--controller KIND`` it shows, open loop, what
that controller would have answered to the same inputs. docs/recording.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, get_args

import numpy as np

from drivers.base import DriveMode, FloatArray
from wmmd.config import ConfigError, build
from wmmd.control.base import Controller, Learning, Retunable
from wmmd.control.options import Kind, TrackingOptions
from wmmd.fnn.persist import FnnStateError, decode
from wmmd.options import WmmdConfig, replace_config
from wmmd.recording import codec
from wmmd.recording.writer import FORMAT, numeric_platform

logger = logging.getLogger(__name__)

EXIT_OK = 0
EXIT_DIFFERS = 1
EXIT_BAD_FILE = 2


class ReplayError(Exception):
    """The file is not a wmmd recording this build can replay (the message says why)."""


@dataclass(frozen=True)
class Header:
    """What a recording's start holds: its metadata, configuration and learned state."""

    meta: dict[str, str]
    source: str
    config: dict[str, Any]
    learner: bytes | None


@dataclass
class Scan:
    """One pass over a recording's records, in file order, to its end or to where it was
    cut off (a daemon killed, a disk full): the metadata, attachments, the reloads'
    options by the cycle they followed, the number of cycles."""

    meta: dict[str, dict[str, str]] = field(default_factory=dict)
    files: dict[str, bytes] = field(default_factory=dict)
    configs: dict[int, list[dict[str, Any]]] = field(default_factory=dict)
    cycles: int = 0
    truncated: str | None = None


def records(path: Path, topics: frozenset[str]) -> Iterator[Any]:
    """Every record of ``path`` in file order, a message only of ``topics`` (as
    ``(topic, record)``); a file cut off ends the iteration with ``Truncated``."""
    from mcap.exceptions import McapError
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader

    channels: dict[int, str] = {}
    with path.open("rb") as f:
        try:
            for record in StreamReader(f).records:
                if isinstance(record, Channel):
                    channels[record.id] = record.topic
                elif isinstance(record, Message):
                    topic = channels.get(record.channel_id, "")
                    if topic in topics:
                        yield topic, record
                else:
                    yield record
        except (McapError, EOFError, ValueError) as exc:
            yield Truncated(f"{type(exc).__name__}: {exc}")


@dataclass(frozen=True)
class Truncated:
    """Where a recording's records end before the file's end (why)."""

    why: str


def scan(path: Path) -> Scan:
    """The first pass (see :class:`Scan`)."""
    from mcap.records import Attachment, Metadata

    out = Scan()
    for item in records(path, frozenset(("/wmmd/cycle", "/wmmd/config"))):
        if isinstance(item, Metadata):
            out.meta[item.name] = dict(item.metadata)
        elif isinstance(item, Attachment):
            out.files[item.name] = item.data
        elif isinstance(item, Truncated):
            out.truncated = item.why
        elif isinstance(item, tuple) and item[0] == "/wmmd/cycle":
            out.cycles += 1
        elif isinstance(item, tuple):
            body = json.loads(item[1].data)
            out.configs.setdefault(int(body["after_cycle"]), []).append(body["controller"])
    return out


def read_header(found: Scan, path: Path) -> Header:
    """The header of a scanned recording (ReplayError naming what is missing)."""
    meta = found.meta
    if "wmmd" not in meta:
        if found.truncated is not None and not meta:
            raise ReplayError(f"{path}: not a readable recording ({found.truncated})")
        raise ReplayError(f"{path}: not a recording of the daemon (no `wmmd` metadata; "
                          "`wmmd record` files hold the telemetry only)")
    if meta["wmmd"].get("format") != FORMAT:
        raise ReplayError(f"{path}: recording format {meta['wmmd'].get('format')!r}, this "
                          f"build replays {FORMAT!r}")
    if "config.json" not in found.files:
        raise ReplayError(f"{path}: no config.json attachment")
    doc = json.loads(found.files["config.json"])
    return Header(meta["wmmd"], str(doc["source"]), doc["config"],
                  found.files.get("learner.wmmdfnn"))


def platform_differences(meta: dict[str, str], model: Path) -> list[str]:
    """How this process and the robot description ``model`` differ from the recording's
    (:func:`wmmd.recording.writer.numeric_platform`); empty: none."""
    here = numeric_platform(model)
    return [f"{k}: recorded {meta.get(k)!r}, here {v!r}" for k, v in here.items()
            if meta.get(k) != v]


def _config(header: Header, kind: Kind | None) -> WmmdConfig:
    try:
        cfg = build(WmmdConfig, header.config, header.source)
    except ConfigError as exc:
        raise ReplayError(f"the recorded configuration does not load here: {exc}") from exc
    object.__setattr__(cfg, "source", header.source)
    if kind is not None and kind != cfg.controller.kind:
        cfg = replace_config(cfg, controller=dataclasses.replace(cfg.controller, kind=kind))
    return cfg


def make_controller(cfg: WmmdConfig, header: Header, same: bool) -> tuple[Controller, str]:
    """The controller of ``cfg`` with the recorded learned state where it fits (the
    recorded controller: it must); returns it and where its learned state came from."""
    from wmmd.build import build_controller
    from wmmd.model import RobotModel

    joints = [j.spec() for j in cfg.robot.joints]
    ctrl = build_controller(cfg, joints, RobotModel.from_mjcf(cfg.robot.model_path()),
                            int(header.meta["command_latency_cycles"]))
    if not isinstance(ctrl, Learning):
        return ctrl, "none (it does not learn)"
    if header.learner is None:
        return ctrl, "fresh (the recording holds none)"
    try:
        ctrl.fnn.import_state(*decode(header.learner, "the recording's learner.wmmdfnn"))
    except FnnStateError as exc:
        if same:
            raise ReplayError(f"the recorded learned state does not load: {exc}") from exc
        return ctrl, f"fresh (the recorded state does not fit {cfg.controller.kind})"
    return ctrl, "recorded"


@dataclass
class Comparison:
    """Recorded against replayed answers, field by field (setpoint, effort_offset, term.*)."""

    compared: int = 0
    mismatched: int = 0
    first_mismatch: int | None = None
    max_abs: dict[str, float] = field(default_factory=dict)

    def add(self, n: int, recorded: dict[str, FloatArray], replayed: dict[str, FloatArray]
            ) -> None:
        """Compare cycle ``n``'s answers (bits, and the largest |difference|)."""
        self.compared += 1
        same = recorded.keys() == replayed.keys()
        for key in recorded.keys() | replayed.keys():
            a, b = recorded.get(key), replayed.get(key)
            if a is None or b is None or a.shape != b.shape:
                self.max_abs[key], same = float("inf"), False
                continue
            bits = np.array_equal(a.view(np.uint64), b.view(np.uint64))
            same &= bits
            diff = 0.0 if bits else _max_abs(a, b)
            self.max_abs[key] = max(self.max_abs.get(key, 0.0), diff)
        if not same:
            self.mismatched += 1
            if self.first_mismatch is None:
                self.first_mismatch = n


def _max_abs(a: FloatArray, b: FloatArray) -> float:
    """max |a − b|, NaN against NaN counting 0, NaN against a number infinite."""
    both = np.isnan(a) & np.isnan(b)
    d = np.where(both, 0.0, np.abs(a - b))
    return float(np.max(np.where(np.isnan(d), np.inf, d))) if d.size else 0.0


def _answer(out: Any) -> dict[str, FloatArray]:
    res = {"setpoint": np.asarray(out.setpoint, dtype=np.float64),
           "effort_offset": np.asarray(out.effort_offset, dtype=np.float64)}
    res.update({f"term.{k}": np.asarray(v, dtype=np.float64) for k, v in out.terms.items()})
    return res


REDRAW_S = 0.25
"""The progress bar's redraw interval (s)."""


class Progress:
    """A progress bar on a terminal (nothing elsewhere), redrawn every REDRAW_S at most."""

    def __init__(self, total: int, stream: IO[str] | None = None) -> None:
        self.total, self.stream = max(total, 1), stream
        self._shown = 0.0

    def update(self, done: int) -> None:
        """Show ``done`` of the total."""
        now = time.monotonic()
        if self.stream is None or (now - self._shown < REDRAW_S and done < self.total):
            return
        self._shown = now
        frac = min(1.0, done / self.total)
        bar = "#" * int(30 * frac)
        self.stream.write(f"\rreplay [{bar:<30}] {100 * frac:3.0f}% {done}/{self.total} cycles")
        if done >= self.total:
            self.stream.write("\n")
        self.stream.flush()


@dataclass
class Series:
    """Per cycle the controller was called: time (s) and each joint's commanded torque
    (N·m: the offset, or the setpoint of a torque drive), recorded and replayed."""

    t: list[float] = field(default_factory=list)
    recorded: list[FloatArray] = field(default_factory=list)
    replayed: list[FloatArray] = field(default_factory=list)


def _cycles(path: Path) -> Iterator[dict[str, Any]]:
    """The cycle messages in the order they were written (to where the file was cut)."""
    for item in records(path, frozenset(("/wmmd/cycle",))):
        if isinstance(item, tuple):
            yield json.loads(item[1].data)


def replay(path: Path, kind: Kind | None = None, plots: Path | None = None,
           progress: IO[str] | None = None) -> dict[str, Any]:
    """Replay ``path``; returns the report (JSON-able). ReplayError for a file that cannot
    be replayed."""
    try:
        found = scan(path)
        header = read_header(found, path)
        return _run(found, header, path, kind, plots, Progress(found.cycles, progress))
    except OSError as exc:
        raise ReplayError(f"{path}: {exc.strerror or exc}") from exc
    except (ValueError, KeyError, TypeError) as exc:
        raise ReplayError(f"{path}: not a readable recording: {exc!r}") from exc


def _retune(ctrl: Controller, options: list[dict[str, Any]], cfg: WmmdConfig, path: Path,
            after: int) -> None:
    """Apply the reloads recorded after cycle ``after`` (ReplayError if one is refused)."""
    if not isinstance(ctrl, Retunable):
        return
    for data in options:
        tuned = build(TrackingOptions, data, str(path), "controller")
        try:
            ctrl.retune(dataclasses.replace(tuned, kind=cfg.controller.kind))
        except ValueError as exc:
            raise ReplayError(f"{path}: the reload recorded after cycle {after} does not "
                              f"apply to {cfg.controller.kind}: {exc}") from exc


def _run(found: Scan, header: Header, path: Path, kind: Kind | None, plots: Path | None,
         bar: Progress) -> dict[str, Any]:
    recorded_kind = header.meta["controller"]
    same = kind is None or kind == recorded_kind
    cfg = _config(header, kind)
    ctrl, start = make_controller(cfg, header, same)
    period = float(header.meta["period_s"])
    cmp, series = Comparison(), Series()
    effort = np.array([j.spec().mode is DriveMode.EFFORT for j in cfg.robot.joints])
    cycles = expected = 0
    gap: int | None = None
    t_first = t_last = None
    started = time.perf_counter()
    for msg in _cycles(path):
        n = int(msg["cycle"])
        if n != expected and gap is None:
            gap = expected  # a dropped cycle: the controller's state no longer the daemon's
        for after in sorted(a for a in found.configs if a < n):
            _retune(ctrl, found.configs.pop(after), cfg, path, after)
        expected, cycles = n + 1, cycles + 1
        bar.update(cycles)
        t_last = float(msg["t"])
        t_first = t_last if t_first is None else t_first
        control = msg["control"]
        if control is None:
            continue
        if control["paused"] and isinstance(ctrl, Learning):
            ctrl.pause_learning()
        out = _answer(ctrl.update(codec.decode_snapshot(msg), codec.decode_reference(msg),
                                  period))
        rec = codec.decode_output(msg)
        if same and gap is None:
            cmp.add(n, rec, out)
        series.t.append(t_last)
        series.recorded.append(np.where(effort, rec["setpoint"], rec["effort_offset"]))
        series.replayed.append(np.where(effort, out["setpoint"], out["effort_offset"]))
    bar.update(bar.total)
    wall = time.perf_counter() - started
    simulated = 0.0 if t_first is None or t_last is None else t_last - t_first
    report: dict[str, Any] = {
        "file": str(path), "recorded_controller": recorded_kind,
        "controller": cfg.controller.kind, "learned_state": start, "cycles": cycles,
        "controlled_cycles": len(series.t), "simulated_s": simulated, "wall_s": wall,
        "speed": simulated / wall if wall > 0 else None,
        "platform": platform_differences(header.meta, cfg.robot.model_path()) or "same",
        "first_missing_cycle": gap, "truncated": found.truncated,
    }
    if isinstance(ctrl, Learning):
        report["rules"] = ctrl.fnn.rules
    if same:
        report.update(exact=cmp.mismatched == 0, compared=cmp.compared,
                      mismatched=cmp.mismatched, first_mismatch=cmp.first_mismatch,
                      max_abs_diff=cmp.max_abs)
    if plots is not None and series.t:
        report["plots"] = [str(p) for p in _plot(series, cfg, recorded_kind, plots)]
    return report


def _plot(series: Series, cfg: WmmdConfig, recorded_kind: str, out: Path) -> list[Path]:
    """One figure: each joint's commanded torque, recorded and replayed, over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    names = [j.name for j in cfg.robot.joints]
    t = np.array(series.t)
    rec, rep = np.array(series.recorded), np.array(series.replayed)
    cols = 2
    rows = (len(names) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(11, 2.2 * rows), sharex=True, squeeze=False)
    for i, name in enumerate(names):
        ax = axes[i // cols][i % cols]
        ax.plot(t, rec[:, i], label=f"recorded ({recorded_kind})", lw=1.2)
        ax.plot(t, rep[:, i], "--", label=f"replayed ({cfg.controller.kind})", lw=1.0)
        ax.set_ylabel(f"{name} (N·m)")
        ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("t (s)")
    for ax in axes.flat[len(names):]:
        ax.set_visible(False)
    axes[0][0].legend(loc="best", fontsize=8)
    fig.suptitle("Commanded torque beyond the drives' own loops")
    fig.tight_layout()
    path = out / "replay_torque.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return [path]


def cmd_replay(args: argparse.Namespace) -> int:
    """``wmmd replay``: print the report (JSON with ``--json``); exit 1 when the recorded
    controller's answers were not reproduced, 2 for a file that cannot be replayed."""
    stream = sys.stderr if sys.stderr.isatty() and not args.json else None
    try:
        report = replay(Path(args.file), args.controller,
                        Path(args.plots) if args.plots else None, stream)
    except ReplayError as exc:
        print(f"wmmd replay: {exc}", file=sys.stderr)
        return EXIT_BAD_FILE
    if args.json:
        print(json.dumps(report))
    else:
        for key, value in report.items():
            print(f"{key}: {value}")
    if report["first_missing_cycle"] is not None:
        print(f"wmmd replay: cycle {report['first_missing_cycle']} and others are not in the "
              "recording (dropped: its queue was full); answers compared up to there",
              file=sys.stderr)
    if report["truncated"] is not None:
        print(f"wmmd replay: the recording ends early ({report['truncated']}): replayed "
              "what it holds (a daemon killed, or a disk full)", file=sys.stderr)
    if report.get("exact") is False:
        where = ("on another platform: " + "; ".join(report["platform"])
                 if report["platform"] != "same" else "on the same platform")
        print(f"wmmd replay: {report['mismatched']} of {report['compared']} answers differ "
              f"from the recording (first at cycle {report['first_mismatch']}, largest "
              f"|difference| {max(report['max_abs_diff'].values()):.3g}) {where}",
              file=sys.stderr)
        return EXIT_DIFFERS
    return EXIT_OK


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register ``wmmd replay``."""
    p = sub.add_parser("replay", help="re-run the controller on a recording's cycles "
                       "(docs/recording.md)")
    p.add_argument("file", help="an MCAP file the daemon recorded (recording.path, --record)")
    p.add_argument("--controller", choices=get_args(Kind),
                   help="answer with this controller instead, open loop (default: the "
                        "recorded one, compared bit for bit)")
    p.add_argument("--plots", metavar="DIR", help="write the commanded torques' figure here")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=cmd_replay)
