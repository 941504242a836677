"""``wmmd state show|reset|export PATH|import PATH``: inspect and manage the learned state.

The directory is ``--dir``, else ``$STATE_DIRECTORY``, else ``state.directory`` of the
configuration (``--config``). Stop the service before ``reset`` or ``import``: a running
daemon checkpoints over them (at its next period and at stop).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

from wmmd.fnn import persist
from wmmd.fnn.persist import FnnStateError
from wmmd.statestore import StateOptions, StateStore, state_directory

logger = logging.getLogger(__name__)


def _directory(args: argparse.Namespace) -> Path:
    if args.dir:
        return Path(args.dir)
    options = StateOptions()
    if args.config:
        from wmmd.options import load_config

        options = load_config(Path(args.config)).state
    return state_directory(options)


def _describe(path: Path) -> list[str]:
    st = path.stat()
    when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(st.st_mtime))
    lines = [f"{path}: {st.st_size} bytes, written {when}"]
    try:
        header, arrays = persist.read(path)
    except FnnStateError as exc:
        return [*lines, f"  unreadable: {exc}"]
    identity = header.get("identity", {})
    if isinstance(identity, dict):
        lines.append(f"  model_digest: {identity.get('model_digest', '?')}")
        lines.append(f"  inputs: {', '.join(map(str, identity.get('input_names', [])))}")
        lines.append(f"  outputs: {', '.join(map(str, identity.get('output_names', [])))}")
    if "centres" in arrays:
        lines.append(f"  rules: {arrays['centres'].shape[0]}")
    counters = header.get("counters")
    if isinstance(counters, dict):
        lines.append(f"  counters: {json.dumps(counters, sort_keys=True)}")
    lines.append("  arrays: " + ", ".join(f"{k}{list(v.shape)}" for k, v in arrays.items()))
    return lines


def cmd_show(args: argparse.Namespace) -> int:
    """Print the state files and what the newest holds."""
    store = StateStore(_directory(args))
    files = store.files()
    if not (store.path.exists() or store.previous.exists()):
        aside = f" ({len(files)} file(s) set aside)" if files else ""
        print(f"{store.directory}: no learned state{aside}")
    for path in files:
        if path in (store.path, store.previous):
            print("\n".join(_describe(path)))
        else:
            print(f"{path}: set aside ({path.stat().st_size} bytes)")
    return 0


def cmd_reset(args: argparse.Namespace) -> int:
    """Set the current and previous state aside (``.reset-<time>``): the next start is fresh."""
    store = StateStore(_directory(args))
    moved = [store.set_aside(p, "reset") for p in (store.path, store.previous) if p.exists()]
    if not moved:
        print(f"{store.directory}: no learned state to reset")
    for path in moved:
        print(f"set aside: {path}")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    """Copy the newest good state file to PATH (verified first)."""
    store = StateStore(_directory(args))
    try:
        source, _, _ = store.read()
    except FnnStateError as exc:
        print(f"wmmd state export: {exc}", file=sys.stderr)
        return 1
    target = Path(args.path)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp",
                               dir=target.resolve().parent)
    os.close(fd)
    shutil.copyfile(source, tmp)
    os.replace(tmp, target)
    print(f"exported {source} to {target}")
    return 0


def cmd_import(args: argparse.Namespace) -> int:
    """Install PATH as the current state (verified first; the current one becomes .prev)."""
    path = Path(args.path)
    try:
        header, arrays = persist.read(path)
    except FnnStateError as exc:
        print(f"wmmd state import: {exc}", file=sys.stderr)
        return 1
    store = StateStore(_directory(args))
    store.open()
    store.save(header, arrays)
    print(f"imported {path} into {store.path} (loaded at the next start if it matches the "
          "robot and network)")
    return 0


def add_parser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register ``wmmd state`` and its subcommands."""
    state = subparsers.add_parser("state", help="inspect and manage the learned state")
    ssub = state.add_subparsers(dest="state_command", required=True, metavar="ACTION")

    def common(p: argparse.ArgumentParser) -> None:
        p.add_argument("--dir", help="state directory (default: $STATE_DIRECTORY, else "
                       "state.directory of --config)")
        p.add_argument("--config", help="configuration file giving state.directory")

    show = ssub.add_parser("show", help="list the state files and what they hold")
    common(show)
    show.set_defaults(func=cmd_show)
    reset = ssub.add_parser("reset", help="set the learned state aside: next start is fresh")
    common(reset)
    reset.set_defaults(func=cmd_reset)
    export = ssub.add_parser("export", help="copy the newest good state to PATH")
    export.add_argument("path", metavar="PATH")
    common(export)
    export.set_defaults(func=cmd_export)
    imp = ssub.add_parser("import", help="install PATH as the current state")
    imp.add_argument("path", metavar="PATH")
    common(imp)
    imp.set_defaults(func=cmd_import)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m wmmd.statecli ACTION …`` (the same as ``wmmd state ACTION …``)."""
    parser = argparse.ArgumentParser(prog="wmmd")
    add_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["state", *(argv if argv is not None else sys.argv[1:])])
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
