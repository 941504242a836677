"""The UML kernel choice (tests/uml/kernel.py) with small fake kernels: executables that act
as ``linux.uml`` does (``--version``; a boot that writes the guest's exit code, or a panic),
booted through the real probe (``timeout``, the init script, the results directory). No UML,
no network: the Debian fetch runs against a fake ``apt-get`` that hands out packages built
here with the real ``dpkg-deb``."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from tests.uml import GuestSpec, boot, guest_environment, probe_boot
from tests.uml.kernel import (
    Kernel,
    NoKernelError,
    Verdict,
    cached_probe,
    choose,
    fetch_debian,
    path_kernel,
    version_at_least,
)

ROOT = Path(__file__).resolve().parents[2]
DEADLINE = 60.0
"""s: for what takes well under a second here."""

BOOTS = """#!/bin/sh
[ "$1" = --version ] && {{ echo {release}; exit 0; }}
echo boot >> {log}
for a; do case "$a" in init=*) init="${{a#init=}}";; esac; done
echo 0 > "$(dirname "$init")/rc"
"""
"""A kernel that boots and runs the command: the guest's exit code 0 appears."""

PANICS = """#!/bin/sh
[ "$1" = --version ] && {{ echo {release}; exit 0; }}
echo boot >> {log}
echo "userspace - ptrace set fp regs failed, errno = 14"
echo "Kernel panic - not syncing: Attempted to kill init! exitcode=0x0000000b"
kill -ABRT $$
"""
"""What Debian 12's 6.1 does on a host with AMX."""


def fake_kernel(where: Path, script: str, release: str = "9.9.9") -> Path:
    """``where/usr/bin/linux.uml`` running ``script``, with its modules beside it as in the
    package (``usr/lib/uml/modules/<release>``); boots are counted in ``where/boots``."""
    binary = where / "usr" / "bin" / "linux.uml"
    binary.parent.mkdir(parents=True)
    (where / "usr" / "lib" / "uml" / "modules" / release).mkdir(parents=True)
    binary.write_text(script.format(release=release, log=where / "boots"))
    binary.chmod(0o755)
    return binary


def boots(binary: Path) -> int:
    log = binary.parents[2] / "boots"
    return len(log.read_text().splitlines()) if log.exists() else 0


def test_a_kernel_that_panics_gives_way_to_the_fallback(tmp_path: Path) -> None:
    panics = fake_kernel(tmp_path / "distro", PANICS, "6.1.176")
    newer = fake_kernel(tmp_path / "fetched", BOOTS, "7.2.7")
    tries = [("distribution", lambda: path_kernel(panics)),
             ("Debian forky", lambda: path_kernel(newer))]

    choice = choose(tries, probe_boot, tmp_path / "cache")

    assert choice.kernel.path == newer
    assert choice.kernel.modules == tmp_path / "fetched/usr/lib/uml/modules/7.2.7"
    assert (boots(panics), boots(newer)) == (1, 1)
    assert "Kernel panic - not syncing: Attempted to kill init!" in choice.reason
    line = choice.line()
    assert line.startswith(f"tests.uml: kernel {newer} (release 7.2.7): "), line
    assert "\n" not in line


def test_the_distribution_kernel_is_kept_when_it_boots(tmp_path: Path) -> None:
    distro = fake_kernel(tmp_path / "distro", BOOTS, "6.1.176")

    def never() -> Kernel:
        raise AssertionError("the fallback must not be fetched")

    choice = choose([("distribution", lambda: path_kernel(distro)), ("Debian forky", never)],
                    probe_boot, tmp_path / "cache")
    assert choice.kernel.path == distro
    assert "boot probe passed" in choice.reason


def test_no_bootable_kernel_says_why_for_each_in_one_line(tmp_path: Path) -> None:
    panics = fake_kernel(tmp_path / "distro", PANICS)

    def offline() -> Kernel:
        raise NoKernelError("apt-get update failed (100): no network")

    with pytest.raises(NoKernelError) as raised:
        choose([("distribution", lambda: path_kernel(panics)), ("Debian forky", offline)],
               probe_boot, tmp_path / "cache")
    message = str(raised.value)
    assert "\n" not in message
    assert message.startswith("no bootable User-Mode-Linux kernel: distribution kernel "), message
    assert "Kernel panic" in message and "Debian forky: apt-get update failed" in message


def test_a_verdict_is_kept_for_the_same_binary_only(tmp_path: Path) -> None:
    binary = fake_kernel(tmp_path / "k", BOOTS)
    cache = tmp_path / "cache"
    tries = [("distribution", lambda: path_kernel(binary))]

    first = choose(tries, probe_boot, cache)
    second = choose(tries, probe_boot, cache)
    assert boots(binary) == 1  # the second choice re-used the verdict
    assert "passed in" in first.reason and "earlier on this host boot" in second.reason

    binary.write_text(binary.read_text() + "# rebuilt\n")  # another binary: probed again
    choose(tries, probe_boot, cache)
    assert boots(binary) == 2


def test_a_probe_that_times_out_is_not_kept(tmp_path: Path) -> None:
    hangs = fake_kernel(tmp_path / "k", "#!/bin/sh\n[ \"$1\" = --version ] && "
                        "{{ echo 1.0; exit 0; }}\necho boot >> {log}\nexec sleep 600\n", "1.0")
    kernel = path_kernel(hangs)

    def short_probe(k: Kernel) -> Verdict:
        return probe_boot(k, timeout=1)

    verdict = cached_probe(kernel, short_probe, tmp_path / "cache")
    assert not verdict.ok and not verdict.definite
    assert "timed out" in verdict.detail
    cached_probe(kernel, short_probe, tmp_path / "cache")
    assert boots(hangs) == 2  # probed again: load is no verdict on the kernel


@pytest.mark.parametrize(("version", "ok"), [
    ("7.2um1", True), ("7.2um2", True), ("7.2.1um1", True), ("7.10um1", True),
    ("7.2um1+b1", True), ("8.0um1", True), ("7.1um9", False), ("6.12.38um1", False),
    ("6.1um4+b13", False), ("7.2~rc1um1", False),
])
def test_a_fetched_package_must_be_at_least_the_tested_one(version: str, ok: bool) -> None:
    assert version_at_least(version, "7.2um1") is ok


def _deb(where: Path, package: str, version: str, files: dict[str, str]) -> Path:
    """A real .deb (``dpkg-deb --build``) holding ``files`` (path → text; executable)."""
    tree = where / f"{package}-tree"
    (tree / "DEBIAN").mkdir(parents=True)
    (tree / "DEBIAN" / "control").write_text(
        f"Package: {package}\nVersion: {version}\nArchitecture: amd64\n"
        "Maintainer: test <test@example.org>\nDescription: test package\n")
    for rel, text in files.items():
        path = tree / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
        path.chmod(0o755)
    deb = where / f"{package}_{version}_amd64.deb"
    subprocess.run(["dpkg-deb", "--root-owner-group", "--build", str(tree), str(deb)],
                   check=True, capture_output=True, timeout=DEADLINE)
    return deb


def fake_archive(tmp_path: Path, uml_version: str) -> tuple[Path, Path]:
    """A bin directory with an ``apt-get`` that serves a ``user-mode-linux`` of
    ``uml_version`` (holding a fake 7.2.7 kernel and its modules) and a ``libc6``, and a
    ``patchelf`` that records its arguments; and the log where both write their calls."""
    debs, bin_dir, log = tmp_path / "debs", tmp_path / "bin", tmp_path / "calls"
    debs.mkdir()
    bin_dir.mkdir()
    _deb(debs, "user-mode-linux", uml_version, {
        "usr/bin/linux.uml": BOOTS.format(release="7.2.7", log=tmp_path / "boots"),
        "usr/lib/uml/modules/7.2.7/modules.dep": ""})
    _deb(debs, "libc6", "2.43-7", {"usr/lib/x86_64-linux-gnu/ld-linux-x86-64.so.2": "",
                                   "usr/lib/x86_64-linux-gnu/libc.so.6": ""})
    (bin_dir / "apt-get").write_text(
        f'#!/bin/sh\necho "apt-get $*" >> {log}\n'
        f'case " $* " in *" download "*) cp {debs}/*.deb . ;; esac\n')
    (bin_dir / "patchelf").write_text(f'#!/bin/sh\necho "patchelf $*" >> {log}\n')
    for tool in ("apt-get", "patchelf"):
        (bin_dir / tool).chmod(0o755)
    return bin_dir, log


def test_a_fetch_unpacks_the_packages_and_points_the_kernel_at_their_glibc(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    bin_dir, log = fake_archive(tmp_path, "7.2um1")
    monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ['PATH']}")
    keyring = tmp_path / "keyring.gpg"
    keyring.write_bytes(b"")
    cache = tmp_path / "cache"

    kernel = fetch_debian("forky", cache, mirror="http://mirror.example/debian",
                          keyring=keyring)

    root = cache / "debian-forky"
    assert kernel.path == root / "uml/usr/bin/linux.uml"
    assert kernel.modules == root / "uml/usr/lib/uml/modules/7.2.7"
    assert (kernel.release, kernel.origin) == ("7.2.7", "Debian forky user-mode-linux 7.2um1")
    calls = log.read_text().splitlines()
    assert [c.split()[-1] for c in calls[:1]] == ["update"]
    assert calls[1].endswith("download user-mode-linux/forky libc6/forky"), calls
    own_sources = f"Dir::Etc::sourcelist={root}/apt/wmmd-uml.sources"
    assert all(own_sources in c and "Dir::Etc::sourceparts=-" in c for c in calls[:2])
    libc = root / "libc/usr/lib/x86_64-linux-gnu"
    assert calls[2] == (f"patchelf --set-interpreter {libc}/ld-linux-x86-64.so.2 "
                        f"--set-rpath {libc} {kernel.path}")
    assert not (root / "debs").exists() and not (root / "apt").exists()  # only what runs

    log.unlink()
    assert fetch_debian("forky", cache, keyring=keyring) == kernel  # the cache, no apt
    assert not log.exists()


def test_an_archive_package_older_than_the_tested_one_is_refused(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    bin_dir, log = fake_archive(tmp_path, "7.1um3")
    monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ['PATH']}")
    keyring = tmp_path / "keyring.gpg"
    keyring.write_bytes(b"")

    with pytest.raises(NoKernelError, match=r"Debian sid has user-mode-linux 7\.1um3, older "
                                            r"than the tested 7\.2um1"):
        fetch_debian("sid", tmp_path / "cache", mirror="http://mirror.example/debian",
                     keyring=keyring)
    assert "patchelf" not in log.read_text()
    assert not (tmp_path / "cache/debian-sid/kernel.json").exists()


def test_sigterm_is_forwarded_to_the_guest_and_the_handler_restored(tmp_path: Path) -> None:
    """The handler only records; the waiting loop forwards (two signals in a row)."""
    binary = fake_kernel(tmp_path / "k", """#!/bin/sh
[ "$1" = --version ] && {{ echo 1.0; exit 0; }}
for a; do case "$a" in init=*) init="${{a#init=}}";; esac; done
dir="$(dirname "$init")"
trap 'echo term > "$dir/got"; exit 0' TERM
sleep 600 & echo ready > "$dir/ready"
wait $!
""", "1.0")
    results = tmp_path / "results"
    results.mkdir()
    spec = GuestSpec(command=["true"], cwd=tmp_path, results=results, env=guest_environment())
    before = signal.getsignal(signal.SIGTERM)

    def terminate_when_ready() -> None:
        end = time.monotonic() + DEADLINE
        while not (results / "ready").exists() and time.monotonic() < end:
            time.sleep(0.01)
        os.kill(os.getpid(), signal.SIGTERM)
        os.kill(os.getpid(), signal.SIGTERM)

    sender = threading.Thread(target=terminate_when_ready)
    sender.start()
    ended = boot(path_kernel(binary), spec, timeout=DEADLINE, console=results / "console")
    sender.join()
    assert ended.signalled and ended.seconds < DEADLINE
    assert (results / "got").read_text().strip() == "term"
    assert signal.getsignal(signal.SIGTERM) is before


def _run_job(argv: list[str], tmp_path: Path, ci: bool) -> subprocess.CompletedProcess[str]:
    """A job with a panicking kernel forced (``tmp_path/k``) and no usable vcan (a name
    ``ip`` refuses)."""
    panics = fake_kernel(tmp_path / "k", PANICS)
    env = {k: v for k, v in os.environ.items() if k != "CI"}
    env.update({"WMMD_UML_KERNEL": str(panics), "WMMD_UML_CACHE": str(tmp_path / "cache"),
                "WMMD_VCAN": "no-such-vcan-interface"})
    if ci:
        env["CI"] = "true"
    return subprocess.run(argv, cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=DEADLINE * 4, check=False)


@pytest.mark.parametrize("ci", [True, False], ids=["ci", "not-ci"])
def test_the_vcan_job_without_a_bootable_kernel(tmp_path: Path, ci: bool) -> None:
    done = _run_job([sys.executable, "-m", "tests.vcan"], tmp_path, ci)
    loud = [ln for ln in done.stderr.splitlines() if ln.startswith("!!!")]
    assert len(loud) == 1, done.stderr
    assert "no bootable User-Mode-Linux kernel" in loud[0] and "Kernel panic" in loud[0]
    if ci:
        assert done.returncode == 1 and "vcan tests FAILED (CI=true)" in loud[0]
    else:
        assert done.returncode == 0 and "vcan tests SKIPPED" in loud[0]


@pytest.mark.parametrize("ci", [True, False], ids=["ci", "not-ci"])
def test_the_systemd_job_without_a_bootable_kernel(tmp_path: Path, ci: bool) -> None:
    done = _run_job([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                     "-m", "systemd", "tests/systemd"], tmp_path, ci)
    output = done.stdout + done.stderr
    if ci:
        assert done.returncode == 1, output
        failed = [ln for ln in output.splitlines() if "systemd tests FAILED (CI=true)" in ln]
        assert len(failed) == 1 and "Kernel panic" in failed[0], output
        assert " passed" not in output
    else:
        assert done.returncode == 0, output
        assert "systemd tests SKIPPED" in output and "Kernel panic" in output


def test_a_run_that_deselects_the_systemd_tests_never_probes_a_kernel(tmp_path: Path) -> None:
    """The unit job (``-m "not vcan and not systemd"``) collects tests/systemd too."""
    done = _run_job([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                     "-m", "not systemd", "tests/systemd"], tmp_path, ci=True)
    assert done.returncode == 5, done.stdout + done.stderr  # nothing selected, nothing failed
    assert boots(tmp_path / "k/usr/bin/linux.uml") == 0
