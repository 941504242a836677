"""Learned state that survives: checkpoints off the control thread, previous file kept,
``kill -9`` during writes, a state file of another shape set aside, ``wmmd state``."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import numpy as np
import pytest

from wmmd.fnn import Fnn, FnnConfig
from wmmd.fnn.persist import FnnStateError
from wmmd.statecli import main as state_main
from wmmd.statestore import (
    Checkpointer,
    StateOptions,
    StateStore,
    state_directory,
)


def _net(n_inputs: int = 2, digest: str = "model-a") -> Fnn:
    return Fnn(FnnConfig(e_min=0.01, d_floor=0.1), n_inputs, 2, [-1.0] * n_inputs,
               [1.0] * n_inputs, [f"x{i}" for i in range(n_inputs)], ["y0", "y1"], digest)


def _trained(n_inputs: int = 2, digest: str = "model-a", seed: int = 0) -> Fnn:
    rng = np.random.default_rng(seed)
    f = _net(n_inputs, digest)
    for _ in range(300):
        x = rng.uniform(-1, 1, n_inputs)
        f.learn(x, [np.sin(3 * x[0]), x[0] * x[1]])
    assert f.rules > 2
    return f


def test_round_trip_through_store_and_fnn_load(tmp_path: Path) -> None:
    f = _trained()
    store = StateStore(tmp_path)
    store.open()
    store.save(*f.export_state())
    g = _net()
    result = store.load_into(g)
    assert result.status == "loaded"
    x = np.array([0.3, -0.4])
    np.testing.assert_array_equal(f.predict(x), g.predict(x))
    assert g.stats() == f.stats()
    h = _net()
    h.load(store.path)  # the same format as Fnn.save
    np.testing.assert_array_equal(h.W, f.W)


def test_previous_good_file_is_kept(tmp_path: Path) -> None:
    store = StateStore(tmp_path)
    store.open()
    f = _trained()
    store.save(*f.export_state())
    first_rules = f.rules
    rng = np.random.default_rng(5)
    for _ in range(200):
        x = rng.uniform(-1, 1, 2)
        f.learn(x, [np.cos(4 * x[1]), x[0]])
    store.save(*f.export_state())
    assert store.previous.exists()
    # the current file is damaged: the previous one loads
    data = bytearray(store.path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    store.path.write_bytes(bytes(data))
    g = _net()
    result = store.load_into(g)
    assert result.status == "loaded-previous"
    assert g.rules == first_rules
    assert [p.name.split("-")[0] for p in result.set_aside] == ["fnn.state.corrupt"]


def test_state_of_another_shape_is_set_aside(tmp_path: Path, caplog: pytest.LogCaptureFixture
                                             ) -> None:
    store = StateStore(tmp_path)
    store.open()
    store.save(*_trained(n_inputs=3).export_state())
    store.save(*_trained(n_inputs=3, seed=1).export_state())
    g = _net(n_inputs=2)
    before = g.stats()
    with caplog.at_level("WARNING"):
        result = store.load_into(g)
    assert result.status == "set-aside"
    assert "does not match" in result.message and "fresh start" in result.message
    assert any("does not match" in r.getMessage() for r in caplog.records)
    assert g.stats() == before and g.rules == 0  # fresh
    assert not store.path.exists() and not store.previous.exists()
    names = sorted(p.name for p in tmp_path.iterdir())
    assert len(names) == 2 and all(".mismatch-" in n for n in names)
    # a fresh start then saves normally beside the files set aside
    store.save(*g.export_state())
    assert store.load_into(_net()).status == "loaded"


def test_state_of_another_robot_is_set_aside(tmp_path: Path) -> None:
    store = StateStore(tmp_path)
    store.open()
    store.save(*_trained(digest="model-a").export_state())
    result = store.load_into(_net(digest="model-b"))
    assert result.status == "set-aside" and "model_digest" in result.message


def test_checkpoints_are_written_by_the_saver_thread(tmp_path: Path) -> None:
    f = _trained()
    writers: list[str] = []

    class Recording(StateStore):
        def save(self, header, arrays) -> None:
            writers.append(threading.current_thread().name)
            super().save(header, arrays)

    now = [0]
    store = Recording(tmp_path)
    store.open()
    cp = Checkpointer(store, f, period_s=1.0, clock=lambda: now[0])
    for _cycle in range(250):  # 5 s of 20 ms cycles
        now[0] += 20_000_000
        cp.cycle_hook()
    assert cp.flush(10.0)
    cp.close(final=True)
    assert writers and set(writers) == {"wmmd-state-saver"}
    assert threading.current_thread().name not in writers
    assert cp.written + cp.superseded == 6  # 5 periodic + 1 at stop
    assert cp.failures == 0
    assert store.load_into(_net()).status == "loaded"


def test_checkpoint_hook_does_no_io_when_not_due(tmp_path: Path) -> None:
    f = _trained()
    store = StateStore(tmp_path)
    cp = Checkpointer(store, f, period_s=0.0)
    for _ in range(100):
        cp.cycle_hook()
    assert cp.written == 0 and not tmp_path.joinpath("fnn.state").exists()
    cp.close(final=False)
    assert not list(tmp_path.iterdir())


WRITER = textwrap.dedent("""
    import sys
    from pathlib import Path
    import numpy as np
    from wmmd.statestore import StateStore
    store = StateStore(Path(sys.argv[1]))
    store.open()
    start = int(sys.argv[2])
    print("ready", flush=True)
    for seq in range(start, start + 100):
        # 2 MB per file: a write takes long enough for kills to land inside it
        arrays = {"a": np.full((512, 256), float(seq)), "b": np.full((512, 256), -float(seq))}
        store.save({"seq": seq}, arrays)
        print(seq, flush=True)
""")

PAUSING_WRITER = textwrap.dedent("""
    import os, sys, threading
    from pathlib import Path
    import numpy as np
    from wmmd.statestore import StateStore
    directory, saves, call, nth = Path(sys.argv[1]), int(sys.argv[2]), sys.argv[3], int(sys.argv[4])
    armed, calls = [False], [0]
    real = getattr(os, call)

    def pausing(*args, **kwargs):
        if armed[0]:
            calls[0] += 1
            if calls[0] == nth:
                print("paused", flush=True)
                threading.Event().wait()  # until kill -9
        return real(*args, **kwargs)

    setattr(os, call, pausing)
    store = StateStore(directory)
    store.open()
    for seq in range(saves):
        armed[0] = seq == saves - 1
        store.save({"seq": seq}, {"a": np.full(1000, float(seq))})
""")


def _loads_whole(directory: Path) -> int:
    """Open the store as the next start does; the seq of the file it reads (whole)."""
    store = StateStore(directory)
    store.open()
    path, header, arrays = store.read()
    assert path == store.path, "the newest file itself must always be whole"
    n = int(header["seq"])
    assert np.all(arrays["a"] == n)
    assert not [p.name for p in directory.iterdir() if p.name.startswith(".")], \
        "open() leaves no temp file of the interrupted save"
    return n


@pytest.mark.parametrize(("call", "nth", "loads"), [
    ("link", 1, "old"),     # the current file not yet linked as .prev
    ("replace", 1, "old"),  # the link made, not yet renamed to .prev
    ("fsync", 1, "old"),    # the new file written to its temp file, not yet synced
    ("replace", 2, "old"),  # the temp file synced, not yet renamed over the current one
    ("fsync", 2, "new"),    # renamed, the directory not yet synced
])
def test_kill_9_at_each_step_of_a_save_loads_a_whole_file(
        tmp_path: Path, call: str, nth: int, loads: str) -> None:
    """The writer stops itself before the ``nth`` call of ``os.<call>`` in its third save
    and is killed there: the state loads whole, the old file or the new one."""
    env = {**os.environ, "PYTHONPATH": os.getcwd()}
    proc = subprocess.Popen([sys.executable, "-c", PAUSING_WRITER, str(tmp_path), "3", call,
                             str(nth)], stdout=subprocess.PIPE, text=True, env=env)
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == "paused"
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    assert _loads_whole(tmp_path) == (1 if loads == "old" else 2)
    assert StateStore(tmp_path).previous.exists()


def test_kill_9_during_checkpoint_writes_always_loads(tmp_path: Path) -> None:
    """``kill -9`` the writer at random moments over at least 100 checkpoint writes: after
    each kill the state loads, whole (every value from one and the same write). How many
    kills land inside a write depends on the machine's load (a figure, printed); each step
    of a save is killed for certain by the test above."""
    rng = random.Random(7)
    env = {**os.environ, "PYTHONPATH": os.getcwd()}
    written, kills, seq, interrupted = 0, 0, 0, 0
    while written < 100 or kills < 20:
        proc = subprocess.Popen([sys.executable, "-c", WRITER, str(tmp_path), str(seq)],
                                stdout=subprocess.PIPE, text=True, env=env)
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == "ready"
        # let it complete 0..4 writes, then kill at a random moment of the next one
        for _ in range(rng.randrange(5)):
            line = proc.stdout.readline()
            if line:
                seq = int(line) + 1
                written += 1
        threading.Event().wait(rng.uniform(0.0, 0.01))
        os.kill(proc.pid, signal.SIGKILL)
        rest = proc.stdout.read()
        proc.wait()
        kills += 1
        for line in rest.split():
            seq = int(line) + 1
            written += 1
        if written == 0:
            continue  # killed before the first file existed: nothing to load yet
        interrupted += bool([p for p in tmp_path.iterdir() if p.name.startswith(".")])
        n = _loads_whole(tmp_path)
        assert n in (seq - 1, seq), (n, seq)  # the last completed write or the one in flight
        assert np.all(StateStore(tmp_path).read()[2]["b"] == -n)
    assert written >= 100 and kills >= 20
    print(f"{written} writes, {kills} kills, {interrupted} inside a write")


def test_state_directory_from_systemd(tmp_path: Path) -> None:
    opts = StateOptions(directory=str(tmp_path / "cfg"))
    assert state_directory(opts, {}) == tmp_path / "cfg"
    assert state_directory(opts, {"STATE_DIRECTORY": "/var/lib/wmmd:/var/lib/x"}) == \
        Path("/var/lib/wmmd")


def test_state_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    d = tmp_path / "state"
    store = StateStore(d)
    store.open()
    f = _trained()
    store.save(*f.export_state())
    assert state_main(["show", "--dir", str(d)]) == 0
    out = capsys.readouterr().out
    assert "fnn.state" in out and f"rules: {f.rules}" in out and "model-a" in out
    exported = tmp_path / "backup.state"
    assert state_main(["export", str(exported), "--dir", str(d)]) == 0
    assert exported.read_bytes() == store.path.read_bytes()
    assert state_main(["reset", "--dir", str(d)]) == 0
    assert not store.path.exists()
    assert state_main(["show", "--dir", str(d)]) == 0
    assert "no learned state" in capsys.readouterr().out
    assert state_main(["import", str(exported), "--dir", str(d)]) == 0
    g = _net()
    assert store.load_into(g).status == "loaded" and g.rules == f.rules
    bad = tmp_path / "bad.state"
    bad.write_bytes(b"not a state file")
    assert state_main(["import", str(bad), "--dir", str(d)]) == 1
    assert "not an FNN state file" in capsys.readouterr().err
    with pytest.raises(FnnStateError):
        StateStore(tmp_path / "empty").read()
