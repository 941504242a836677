"""Which User-Mode-Linux kernel the guests boot, chosen at run time.

The distribution's ``linux.uml`` (modules in ``/usr/lib/uml/modules/<release>``) is used when
it boots here. Debian 12's 6.1 (and 13's 6.12) panic at once on hosts whose CPU has AMX (the
kernel's buffer for the host's extended FPU state is too small), so when the probe fails a
newer kernel is fetched from Debian's archive, testing (forky) first, then unstable (sid):
``apt-get download`` with a sources file, lists and caches of its own (apt checks the
signatures with the archive keyring already on the machine; nothing is installed into the
system), ``dpkg -x`` of ``user-mode-linux`` and ``libc6`` into :func:`cache_dir`, and
``patchelf`` points the kernel binary at that glibc (it needs a newer one than Debian 12's).

A probe boots a kernel with ``true`` (a few seconds). Its verdict is kept in the cache,
keyed by the kernel binary (path, size, mtime), its modules and the host's boot id, so the
vcan job and the systemd job of one run do not probe twice.

``$WMMD_UML_KERNEL`` forces the choice: ``distro``, ``fetched`` or an absolute path to a
``linux.uml`` (its modules are looked for in ``../lib/uml/modules/<release>`` beside it, then
in ``/usr/lib/uml/modules``). ``$WMMD_UML_CACHE`` moves the cache.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import logging
import os
import shutil
import subprocess
import tempfile
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path

logger = logging.getLogger(__name__)

ENV_CHOICE = "WMMD_UML_KERNEL"
ENV_CACHE = "WMMD_UML_CACHE"
DISTRO_KERNEL = "linux.uml"
DISTRO_MODULES = Path("/usr/lib/uml/modules")
SUITES = ("forky", "sid")
"""Debian suites a newer kernel is fetched from, in this order (testing moves slower)."""
TESTED_VERSION = "7.2um1"
"""The oldest ``user-mode-linux`` package accepted from the archive: the one tested here
(kernel 7.2.7). The archive keeps only a suite's current version; newer ones must pass the
probe like any other."""
KEYRING = Path("/usr/share/keyrings/debian-archive-keyring.gpg")
DEFAULT_MIRROR = "http://deb.debian.org/debian"
COMMAND_TIMEOUT = 600.0
"""s: one apt-get/dpkg/patchelf call (a download of ~40 MB on a slow link)."""
META = "kernel.json"


class NoKernelError(RuntimeError):
    """No bootable kernel could be had; the message (one line) says why, per candidate."""


@dataclass(frozen=True)
class Kernel:
    """A ``linux.uml`` binary and the module tree of its release."""

    path: Path
    modules: Path
    """``<...>/modules/<release>``: bound at ``/lib/modules/<release>`` in the guest."""
    release: str
    origin: str
    """What it is, for the log: ``distribution``, ``Debian forky 7.2um1``, ``WMMD_UML_KERNEL``."""


@dataclass(frozen=True)
class Verdict:
    """What a probe boot showed."""

    ok: bool
    detail: str
    """One line: why it failed (the panic line, a failed setup step), or empty."""
    seconds: float
    definite: bool = True
    """False when the probe timed out (load, not the kernel): such a verdict is not kept."""
    cached: bool = False


@dataclass(frozen=True)
class Choice:
    """The kernel the guests boot and why."""

    kernel: Kernel
    reason: str

    def line(self) -> str:
        """The log line: ``tests.uml: kernel PATH (release X): REASON``."""
        k = self.kernel
        return f"tests.uml: kernel {k.path} (release {k.release}): {self.reason}"


Probe = Callable[[Kernel], Verdict]
Candidate = tuple[str, Callable[[], Kernel]]


def in_ci(env: Mapping[str, str] | None = None) -> bool:
    """True when ``$CI`` says this is a CI run (``true``, ``1`` or ``yes``)."""
    env = os.environ if env is None else env
    return env.get("CI", "").strip().lower() in ("true", "1", "yes")


def cache_dir(env: Mapping[str, str] | None = None) -> Path:
    """``$WMMD_UML_CACHE``, else ``${XDG_CACHE_HOME:-~/.cache}/wmmd-uml`` (outside the
    checkout: a fetched kernel is ~180 MB)."""
    env = os.environ if env is None else env
    if env.get(ENV_CACHE):
        return Path(env[ENV_CACHE]).expanduser().resolve()
    base = env.get("XDG_CACHE_HOME") or str(Path(env.get("HOME", "~")) / ".cache")
    return (Path(base).expanduser() / "wmmd-uml").resolve()


def version_at_least(version: str, minimum: str) -> bool:
    """Debian version order (``dpkg --compare-versions``): ``version`` >= ``minimum``."""
    return subprocess.run(["dpkg", "--compare-versions", version, "ge", minimum],
                          check=False, capture_output=True, timeout=30).returncode == 0


def _one_line(text: str) -> str:
    return " ".join(text.split())


def _tool(*names: str) -> None:
    for name in names:
        if shutil.which(name) is None:
            raise NoKernelError(f"{name} is not installed")


def _call(argv: Sequence[str], cwd: Path | None = None) -> str:
    """Run a fetch step; its stdout, or NoKernelError naming the step and its last error."""
    try:
        done = subprocess.run(list(argv), cwd=cwd, check=False, capture_output=True, text=True,
                              timeout=COMMAND_TIMEOUT, env={**os.environ, "LC_ALL": "C"})
    except (OSError, subprocess.TimeoutExpired) as e:
        raise NoKernelError(f"{' '.join(argv[:1])}: {_one_line(str(e))}") from e
    if done.returncode != 0:
        errors = [ln for ln in done.stderr.splitlines() if ln.strip()] or ["(no message)"]
        words = [a for a in argv if not a.startswith("-") and "::" not in a]
        raise NoKernelError(f"{' '.join(words[:3])} failed ({done.returncode}): "
                                f"{_one_line(errors[-1])}")
    return done.stdout


def release_of(binary: Path) -> str:
    """The kernel release a ``linux.uml`` reports (``--version``, no boot)."""
    out = _call([str(binary), "--version"]).strip()
    if not out or len(out.split()) != 1:
        raise NoKernelError(f"{binary} --version said {out!r}, not a release")
    return out


def distro_kernel() -> Kernel:
    """The distribution's ``linux.uml`` and its modules."""
    found = shutil.which(DISTRO_KERNEL)
    if found is None:
        raise NoKernelError(f"{DISTRO_KERNEL} is not installed")
    path = Path(found).resolve()
    release = release_of(path)
    modules = DISTRO_MODULES / release
    if not modules.is_dir():
        raise NoKernelError(f"{path} has no modules in {modules}")
    return Kernel(path, modules, release, "distribution")


def path_kernel(path: Path) -> Kernel:
    """A ``linux.uml`` named by its absolute path (``$WMMD_UML_KERNEL``)."""
    if not path.is_absolute() or not os.access(path, os.X_OK):
        raise NoKernelError(f"{ENV_CHOICE}={path} is not an absolute path to an executable")
    release = release_of(path)
    for base in (path.resolve().parent.parent / "lib" / "uml" / "modules", DISTRO_MODULES):
        if (base / release).is_dir():
            return Kernel(path, base / release, release, ENV_CHOICE)
    raise NoKernelError(f"no modules for {path} (release {release}) beside it or in "
                            f"{DISTRO_MODULES}")


def debian_mirror(apt_dir: Path = Path("/etc/apt")) -> str:
    """The Debian mirror the machine's apt uses (first ``.../debian`` URI), else
    :data:`DEFAULT_MIRROR`."""
    files = [apt_dir / "sources.list", *sorted((apt_dir / "sources.list.d").glob("*.sources")),
             *sorted((apt_dir / "sources.list.d").glob("*.list"))]
    for file in files:
        with contextlib.suppress(OSError):
            for line in file.read_text().splitlines():
                words = line.split("#", 1)[0].split()
                for word in words[1:]:
                    if word.startswith(("http://", "https://")) and word.rstrip("/").endswith(
                            "/debian"):
                        return word.rstrip("/")
    return DEFAULT_MIRROR


def _apt_options(root: Path, sources: Path) -> list[str]:
    return ["-o", f"Dir::Etc::sourcelist={sources}", "-o", "Dir::Etc::sourceparts=-",
            "-o", f"Dir::State::Lists={root / 'lists'}", "-o", f"Dir::Cache={root / 'cache'}",
            "-o", "APT::Sandbox::User=root", "-q"]


def _load_cached(meta: Path) -> Kernel | None:
    with contextlib.suppress(OSError, ValueError, KeyError, TypeError):
        data = json.loads(meta.read_text())
        kernel = Kernel(Path(data["path"]), Path(data["modules"]), data["release"],
                        data["origin"])
        if os.access(kernel.path, os.X_OK) and kernel.modules.is_dir():
            return kernel
    return None


def fetch_debian(suite: str, cache: Path, mirror: str | None = None,
                 keyring: Path = KEYRING, minimum: str = TESTED_VERSION) -> Kernel:
    """The ``user-mode-linux`` of Debian ``suite``, from the cache or fetched into it.

    Commands (``O`` = the apt options of :func:`_apt_options`: own sources file, lists and
    cache under ``<cache>/debian-<suite>/apt``): ``apt-get O update``, ``apt-get O download
    user-mode-linux/<suite> libc6/<suite>``, ``dpkg -x`` of both, ``patchelf
    --set-interpreter <libc>/ld-linux-x86-64.so.2 --set-rpath <libc> linux.uml``. A package
    older than ``minimum`` is refused. The metadata file is written last: a directory without
    it is an interrupted fetch and is redone."""
    root = cache / f"debian-{suite}"
    meta = root / META
    cached = _load_cached(meta)
    if cached is not None:
        return cached
    _tool("apt-get", "dpkg-deb", "patchelf")
    if not keyring.is_file():
        raise NoKernelError(f"no Debian archive keyring at {keyring} to check signatures")
    shutil.rmtree(root, ignore_errors=True)
    apt, debs = root / "apt", root / "debs"
    for d in (apt / "lists" / "partial", apt / "cache" / "archives" / "partial", debs):
        d.mkdir(parents=True)
    sources = apt / "wmmd-uml.sources"
    sources.write_text(f"Types: deb\nURIs: {mirror or debian_mirror()}\nSuites: {suite}\n"
                       f"Components: main\nSigned-By: {keyring}\n")
    options = _apt_options(apt, sources)
    logger.warning("fetching user-mode-linux and libc6 from Debian %s into %s", suite, root)
    _call(["apt-get", *options, "update"])
    _call(["apt-get", *options, "download", f"user-mode-linux/{suite}", f"libc6/{suite}"],
          cwd=debs)
    uml_deb, libc_deb = (_one_deb(debs, name) for name in ("user-mode-linux", "libc6"))
    version = _call(["dpkg-deb", "-f", str(uml_deb), "Version"]).strip()
    if not version_at_least(version, minimum):
        raise NoKernelError(f"Debian {suite} has user-mode-linux {version}, older than "
                                f"the tested {minimum}")
    _call(["dpkg-deb", "-x", str(uml_deb), str(root / "uml")])
    _call(["dpkg-deb", "-x", str(libc_deb), str(root / "libc")])
    loaders = sorted((root / "libc").glob("usr/lib/*-linux-gnu/ld-linux*.so.*"))
    if not loaders:
        raise NoKernelError(f"no ld-linux in {libc_deb.name}")
    binary = root / "uml" / "usr" / "bin" / DISTRO_KERNEL
    _call(["patchelf", "--set-interpreter", str(loaders[0]), "--set-rpath",
           str(loaders[0].parent), str(binary)])
    release = release_of(binary)
    modules = root / "uml" / "usr" / "lib" / "uml" / "modules" / release
    if not modules.is_dir():
        raise NoKernelError(f"user-mode-linux {version} has no modules for {release}")
    kernel = Kernel(binary, modules, release, f"Debian {suite} user-mode-linux {version}")
    shutil.rmtree(debs)
    shutil.rmtree(apt)
    meta.write_text(json.dumps({k: str(v) for k, v in asdict(kernel).items()}, indent=1))
    return kernel


def _one_deb(directory: Path, package: str) -> Path:
    found = sorted(directory.glob(f"{package}_*.deb"))
    if len(found) != 1:
        raise NoKernelError(f"apt-get download gave {len(found)} {package} packages")
    return found[0]


def _boot_id() -> str:
    with contextlib.suppress(OSError):
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    return "unknown"


def verdict_key(kernel: Kernel) -> str:
    """What a verdict holds for: the binary (path, size, mtime), its modules, this host boot."""
    st = kernel.path.stat()
    text = "\0".join((str(kernel.path), str(st.st_size), str(st.st_mtime_ns),
                      str(kernel.modules), _boot_id()))
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def cached_probe(kernel: Kernel, probe: Probe, cache: Path) -> Verdict:
    """The kept verdict for ``kernel`` on this host boot, else ``probe(kernel)`` (kept when
    definite)."""
    file = cache / "verdicts" / f"{verdict_key(kernel)}.json"
    with contextlib.suppress(OSError, ValueError, TypeError):
        data = json.loads(file.read_text())
        return Verdict(bool(data["ok"]), str(data["detail"]), float(data["seconds"]),
                       cached=True)
    verdict = probe(kernel)
    if verdict.definite:
        file.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile("w", dir=file.parent, delete=False) as f:
            json.dump({"ok": verdict.ok, "detail": verdict.detail, "seconds": verdict.seconds,
                       "kernel": str(kernel.path)}, f)
        Path(f.name).replace(file)
    return verdict


def candidates(setting: str, cache: Path) -> list[Candidate]:
    """The kernels to try for ``$WMMD_UML_KERNEL`` = ``setting`` (empty: ``auto``)."""
    fetched: list[Candidate] = [(f"Debian {s}", partial(fetch_debian, s, cache)) for s in SUITES]
    distro: list[Candidate] = [("distribution", distro_kernel)]
    if setting in ("", "auto"):
        return distro + fetched
    if setting == "distro":
        return distro
    if setting == "fetched":
        return fetched
    return [(f"{ENV_CHOICE}={setting}", lambda: path_kernel(Path(setting)))]


@contextlib.contextmanager
def _locked(cache: Path) -> Iterator[None]:
    """Serialises choices (probes, fetches) between processes sharing ``cache``."""
    cache.mkdir(parents=True, exist_ok=True)
    with (cache / "lock").open("w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _probe_words(verdict: Verdict) -> str:
    return ("boot probe passed earlier on this host boot" if verdict.cached
            else f"boot probe passed in {verdict.seconds:.1f} s")


def choose(tries: Sequence[Candidate], probe: Probe, cache: Path) -> Choice:
    """The first candidate that can be had and passes the probe; the reason names what was
    tried before it. NoKernelError (one line, every candidate's failure) if none."""
    failed: list[str] = []
    with _locked(cache):
        for name, get in tries:
            try:
                kernel = get()
            except NoKernelError as e:
                failed.append(f"{name}: {e}")
                continue
            verdict = cached_probe(kernel, probe, cache)
            if verdict.ok:
                before = f"{'; '.join(failed)}; so " if failed else ""
                return Choice(kernel, f"{before}{kernel.origin} kernel: {_probe_words(verdict)}")
            failed.append(f"{name} kernel {kernel.path} (release {kernel.release}) does not "
                          f"boot here: {verdict.detail}")
    raise NoKernelError("no bootable User-Mode-Linux kernel: " + "; ".join(failed))
