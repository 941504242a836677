"""Saving and loading the learned state: round trip, atomicity, refusal of bad files."""

from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from wmmd.fnn import Fnn, FnnConfig, FnnStateError
from wmmd.fnn.persist import MAGIC


def _net(cfg: FnnConfig | None = None, names: tuple[str, str] = ("x0", "x1"),
         digest: str = "digest-a", high: float = 1.0) -> Fnn:
    return Fnn(cfg or FnnConfig(e_min=0.01, d_floor=0.1), 2, 2, [-1.0, -1.0], [high, high],
               list(names), ["y0", "y1"], digest)


def _trained(seed: int = 0, cfg: FnnConfig | None = None) -> Fnn:
    rng = np.random.default_rng(seed)
    f = _net(cfg)
    for _ in range(300):
        x = rng.uniform(-1, 1, 2)
        f.learn(x, [np.sin(3 * x[0]), x[0] * x[1]])
    assert f.rules > 2
    return f


def _snapshot(f: Fnn) -> list[np.ndarray]:
    return [a.copy() for a in (f.C, f.S, f.W, f.P_weight, f.P_premise, f.window.z)]


@pytest.mark.parametrize("mode", ["decoupled", "global"])
def test_save_load_round_trip_is_exact(tmp_path: Path, mode: str) -> None:
    cfg = FnnConfig(e_min=0.01, d_floor=0.1, premise_mode=mode)
    f = _trained(cfg=cfg)
    f.save(tmp_path / "fnn.state")
    g = _net(cfg)
    g.load(tmp_path / "fnn.state")
    for a, b in zip(_snapshot(f), _snapshot(g), strict=True):
        np.testing.assert_array_equal(a, b)
    assert g.stats() == f.stats()
    x, t = np.array([0.3, -0.2]), np.array([0.5, 0.1])
    np.testing.assert_array_equal(f.predict(x), g.predict(x))
    assert f.learn(x, t) == g.learn(x, t)  # identical learning after the load, too
    np.testing.assert_array_equal(f.W, g.W)
    assert list(tmp_path.iterdir()) == [tmp_path / "fnn.state"]  # no temporary left


@settings(max_examples=8, deadline=None)
@given(st.lists(st.tuples(st.floats(-2, 2), st.floats(-2, 2)), min_size=1, max_size=10))
def test_loaded_network_gives_identical_outputs(tmp_path_factory, probes) -> None:
    path = tmp_path_factory.mktemp("p") / "s"
    f = _trained(seed=1)
    f.save(path)
    g = _net()
    g.load(path)
    for x in probes:
        np.testing.assert_array_equal(f.predict(list(x)), g.predict(list(x)))


def _assert_refused(path: Path, match: str, g: Fnn | None = None) -> None:
    g = g or _trained(seed=7)
    before, stats = _snapshot(g), g.stats()
    with pytest.raises(FnnStateError, match=match):
        g.load(path)
    for a, b in zip(before, _snapshot(g), strict=True):
        np.testing.assert_array_equal(a, b)
    assert g.stats() == stats


@pytest.mark.parametrize("keep", [0, 5, 20, 200, -1])
def test_truncated_file_refused(tmp_path: Path, keep: int) -> None:
    path = tmp_path / "s"
    _trained().save(path)
    data = path.read_bytes()
    path.write_bytes(data[:keep] if keep >= 0 else data[:-1])
    _assert_refused(path, "not an FNN state file|truncated or corrupt")


def test_corrupt_byte_refused(tmp_path: Path) -> None:
    path = tmp_path / "s"
    _trained().save(path)
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    _assert_refused(path, "truncated or corrupt")


def test_missing_and_foreign_files_refused(tmp_path: Path) -> None:
    _assert_refused(tmp_path / "nope", "cannot read")
    (tmp_path / "foreign").write_text("rules: 3\n" * 10)
    _assert_refused(tmp_path / "foreign", "not an FNN state file")


def _rewrite_header(path: Path, edit) -> None:
    """Re-seal a valid file after editing its JSON header (as another build would write)."""
    import hashlib

    data = path.read_bytes()[:-32]
    (n,) = struct.unpack_from("<Q", data, len(MAGIC))
    start = len(MAGIC) + 8
    doc = json.loads(data[start:start + n])
    edit(doc)
    head = json.dumps(doc).encode()
    body = MAGIC + struct.pack("<Q", len(head)) + head + data[start + n:]
    path.write_bytes(body + hashlib.sha256(body).digest())


def test_other_format_version_refused(tmp_path: Path) -> None:
    path = tmp_path / "s"
    _trained().save(path)
    _rewrite_header(path, lambda d: d.update(format_version=99))
    _assert_refused(path, "format version 99")


@pytest.mark.parametrize("other, match", [
    (lambda: _net(names=("a", "b")), "input_names"),
    (lambda: _net(digest="digest-b"), "model_digest"),
    (lambda: _net(high=2.0), "input_high"),
    (lambda: _net(FnnConfig(e_min=0.01, d_floor=0.1, premise_mode="global")), "premise_mode"),
    (lambda: _net(FnnConfig(e_min=0.01, d_floor=0.1, max_rules=2)), "cap"),
])
def test_mismatched_identity_or_shape_refused(tmp_path: Path, other, match: str) -> None:
    path = tmp_path / "s"
    _trained().save(path)
    _assert_refused(path, match, other())


def test_inconsistent_array_shape_refused(tmp_path: Path) -> None:
    path = tmp_path / "s"
    _trained().save(path)

    def drop_rule(doc: dict[str, Any]) -> None:
        doc["arrays"][0]["shape"][0] -= 1  # centres claim one rule fewer
        doc["arrays"][0]["nbytes"] -= 16
        doc["arrays"][1]["nbytes"] += 16  # keep the byte layout plausible
    _rewrite_header(path, drop_rule)
    _assert_refused(path, "shape|fit")


def test_failed_load_leaves_caller_free_to_start_fresh(tmp_path: Path) -> None:
    path = tmp_path / "s"
    path.write_bytes(b"garbage")
    f = _net()
    with pytest.raises(FnnStateError):
        f.load(path)
    assert f.rules == 0
    f.learn([0.1, 0.1], [1.0, 2.0])
    assert f.rules == 1
