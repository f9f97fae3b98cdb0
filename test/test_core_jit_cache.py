"""The kernels' on-disk cache works when the package directory is read-only, for real.

A copy of the package goes into a directory the child process cannot write, and the child
runs as an unprivileged user: as root (CI, this machine) permissions would not stop a single
write, so the child is ``nobody`` (uid 65534) through ``setpriv``, keeping only
CAP_DAC_READ_SEARCH so that it can *read* an interpreter installed under ``/root`` (that
capability bypasses read and search checks, never write checks). As another user the
child is that user and the copy is made read-only with chmod.

Shown here, each by a fresh process on that copy (core/linalg.py, which compiles in
seconds): with ``NUMBA_CACHE_DIR`` unset jit.py picks ``$XDG_CACHE_HOME/soft_dosmc_ros/numba``
and the first process writes its cache there, the second loads every kernel it calls from
it (``stats.cache_hits`` > 0, ``stats.cache_misses`` == 0); the same with an explicit
``NUMBA_CACHE_DIR``; without any writable home a private directory under ``$TMPDIR``, which
is refused (no cache, a warning, still correct answers) when someone else owns it. And a
change to a kernel's callee in *another* file recompiles the caller (numba alone would keep
loading the caller built with the old callee), while a change to a core file the kernel's
module does not import recompiles nothing.
"""
from __future__ import annotations

import json
import os
import shutil
import stat
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "soft_dosmc_ros"
AS_ROOT = os.geteuid() == 0
NOBODY = 65534
UID = NOBODY if AS_ROOT else os.getuid()
SETPRIV = shutil.which("setpriv")

pytestmark = pytest.mark.skipif(AS_ROOT and SETPRIV is None,
                                reason="running as root needs setpriv (util-linux) to drop to nobody")

#: The child: call the kernels named on the command line, report what jit.py chose, what
#: the dispatchers saw and whether the package directory was writable to it.
CHILD = r"""
import json, os, sys, warnings
warnings.simplefilter("always")
import numpy as np
from soft_dosmc_ros.core import jit
pkg = os.path.dirname(jit.__file__)
try:
    with open(os.path.join(pkg, "write-probe"), "w"):
        pass
    writable = True
except OSError:
    writable = False
out = {"uid": os.getuid(), "package_writable": writable, "source": jit.CACHE_SOURCE,
       "root": None if jit.cache_root() is None else str(jit.cache_root()),
       "env": os.environ.get("NUMBA_CACHE_DIR"), "values": {}}
what = sys.argv[1:]
if "linalg" in what:
    from soft_dosmc_ros.core import linalg
    A = np.array([[4.0, 1.0], [1.0, 3.0]]); b = np.array([1.0, 2.0])
    x = np.empty(2); L = np.empty((2, 2))
    assert linalg.cholesky_solve(A, b, x, L)
    y = np.empty(2)
    assert linalg.lu_solve_vector(A, b, y)
    out["values"]["cholesky"] = x.tolist()
    out["values"]["lu"] = y.tolist()
if "probe" in what:
    from soft_dosmc_ros.core import _jit_probe
    out["values"]["probe"] = _jit_probe.caller(1.5)
out["kernels"] = {s.name.split("soft_dosmc_ros.core.", 1)[1]: [s.cache_hits, s.cache_misses]
                  for s in jit.kernel_states() if s.signatures}
print(json.dumps(out))
"""

PROBE = '''"""test-only: a kernel calling a kernel of another file."""
from ._jit_probe_callee import callee
from .jit import kernel


@kernel
def caller(x):
    return callee(x) + 1.0
'''
CALLEE = '''"""test-only: the callee of _jit_probe.caller."""
from .jit import kernel


@kernel
def callee(x):
    return {factor} * x
'''

EXPECTED_CHOLESKY = [1.0 / 11.0, 7.0 / 11.0]     # [[4, 1], [1, 3]] x = [1, 2]


def _chown(path: Path) -> None:
    if AS_ROOT:
        os.chown(path, NOBODY, NOBODY)


@pytest.fixture
def sandbox():
    """A temp dir everyone may enter: ``pkg/`` a read-only copy of the package (+ probes),
    and a helper making directories the child's user owns."""
    top = Path(tempfile.mkdtemp(prefix="sdr_jit_cache_"))
    top.chmod(0o755)
    try:
        pkg_root = top / "pkg"
        shutil.copytree(PACKAGE, pkg_root / "soft_dosmc_ros",
                        ignore=shutil.ignore_patterns("__pycache__", "*.nbi", "*.nbc", "*.pyc"))
        core = pkg_root / "soft_dosmc_ros" / "core"
        (core / "_jit_probe.py").write_text(PROBE, encoding="utf-8")
        (core / "_jit_probe_callee.py").write_text(CALLEE.format(factor="2.0"), encoding="utf-8")
        _read_only(pkg_root)
        yield top
    finally:
        for path in [top, *top.rglob("*")]:   # chmod back so that we can delete the copy
            if not path.is_symlink():
                path.chmod(stat.S_IMODE(path.stat().st_mode) | stat.S_IWUSR)
        shutil.rmtree(top, ignore_errors=True)


def _read_only(root: Path) -> None:
    for path in [root, *root.rglob("*")]:
        mode = 0o555 if path.is_dir() else 0o444
        path.chmod(mode)


def _user_dir(path: Path, mode: int = 0o700) -> Path:
    path.mkdir(parents=True)
    _chown(path)
    path.chmod(mode)
    return path


def _set_callee(top: Path, factor: str) -> None:
    callee = top / "pkg" / "soft_dosmc_ros" / "core" / "_jit_probe_callee.py"
    callee.chmod(0o644)
    callee.write_text(CALLEE.format(factor=factor), encoding="utf-8")
    callee.chmod(0o444)


def _append_comment(path: Path) -> None:
    path.chmod(0o644)
    with open(path, "a", encoding="utf-8") as handle:
        handle.write("\n# changed by test_core_jit_cache\n")
    path.chmod(0o444)


def run_child(top: Path, *what: str, **env_extra: str) -> dict:
    env = {"PATH": os.environ.get("PATH", "/usr/bin:/bin"), "PYTHONPATH": str(top / "pkg"),
           "HOME": "/nonexistent", "PYTHONDONTWRITEBYTECODE": "1", "LANG": "C.UTF-8"}
    env.update(env_extra)
    cmd = [sys.executable, "-c", CHILD, *what]
    if AS_ROOT:
        cmd = [SETPRIV, f"--reuid={NOBODY}", f"--regid={NOBODY}", "--clear-groups",
               "--inh-caps=-all,+dac_read_search", "--ambient-caps=+dac_read_search", *cmd]
    proc = subprocess.run(cmd, cwd=str(top), env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    result["stderr"] = proc.stderr
    assert result["uid"] == UID
    assert result["package_writable"] is False, "the copy must be read-only to the child"
    return result


def _cache_files(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob("*") if p.suffix in (".nbi", ".nbc"))


def _assert_loaded(result: dict, names) -> None:
    for name in names:
        hits, misses = result["kernels"][name]
        assert hits > 0 and misses == 0, (name, result["kernels"])


def test_xdg_cache_when_the_package_is_read_only(sandbox):
    xdg = _user_dir(sandbox / "xdg")
    first = run_child(sandbox, "linalg", XDG_CACHE_HOME=str(xdg))
    chosen = xdg / "soft_dosmc_ros" / "numba"
    assert first["source"] == "XDG_CACHE_HOME" and first["root"] == str(chosen)
    assert first["env"] == str(chosen)           # exported: child processes agree
    assert first["values"]["cholesky"] == pytest.approx(EXPECTED_CHOLESKY, rel=1e-14)
    assert first["values"]["lu"] == pytest.approx(EXPECTED_CHOLESKY, rel=1e-14)
    called = ("linalg.cholesky_solve", "linalg.lu_solve_vector")
    for name in called:
        hits, misses = first["kernels"][name]
        assert misses > 0 and hits == 0, first["kernels"]
    written = _cache_files(chosen)
    assert any(p.name.startswith("linalg.cholesky_solve-") and p.suffix == ".nbc" for p in written)
    assert all(p.stat().st_uid == UID for p in written)
    assert not list((sandbox / "pkg").rglob("*.nbi")), "nothing may land in the package"

    second = run_child(sandbox, "linalg", XDG_CACHE_HOME=str(xdg))
    _assert_loaded(second, called)
    assert second["values"] == first["values"]


def test_explicit_numba_cache_dir(sandbox):
    explicit = _user_dir(sandbox / "explicit")
    xdg = _user_dir(sandbox / "xdg")
    first = run_child(sandbox, "linalg", NUMBA_CACHE_DIR=str(explicit), XDG_CACHE_HOME=str(xdg))
    assert first["source"] == "NUMBA_CACHE_DIR" and first["root"] == str(explicit)
    assert any(p.suffix == ".nbc" for p in _cache_files(explicit))
    assert not _cache_files(xdg)
    second = run_child(sandbox, "linalg", NUMBA_CACHE_DIR=str(explicit), XDG_CACHE_HOME=str(xdg))
    _assert_loaded(second, ("linalg.cholesky_solve", "linalg.lu_solve_vector"))


def test_a_changed_callee_in_another_file_recompiles_its_caller(sandbox):
    xdg = _user_dir(sandbox / "xdg")
    first = run_child(sandbox, "probe", XDG_CACHE_HOME=str(xdg))
    assert first["values"]["probe"] == 2.0 * 1.5 + 1.0
    assert first["kernels"]["_jit_probe.caller"][1] > 0
    warm = run_child(sandbox, "probe", XDG_CACHE_HOME=str(xdg))
    _assert_loaded(warm, ("_jit_probe.caller",))
    # a core file the probe does not import changes: nothing of the probe recompiles
    _append_comment(sandbox / "pkg" / "soft_dosmc_ros" / "core" / "simulation" / "metrics.py")
    unrelated = run_child(sandbox, "probe", XDG_CACHE_HOME=str(xdg))
    _assert_loaded(unrelated, ("_jit_probe.caller",))
    # the callee changes, the caller's file does not: numba's own stamp would load the old
    # machine code (3.0 again); the core's digest in the stamp makes it recompile
    _set_callee(sandbox, "3.0")
    changed = run_child(sandbox, "probe", XDG_CACHE_HOME=str(xdg))
    assert changed["values"]["probe"] == 3.0 * 1.5 + 1.0
    assert changed["kernels"]["_jit_probe.caller"] == [0, 1]
    again = run_child(sandbox, "probe", XDG_CACHE_HOME=str(xdg))
    _assert_loaded(again, ("_jit_probe.caller",))
    assert again["values"]["probe"] == 3.0 * 1.5 + 1.0


def test_no_writable_home_falls_back_to_a_private_temp_dir(sandbox):
    tmp = _user_dir(sandbox / "tmp", 0o755)
    first = run_child(sandbox, "probe", TMPDIR=str(tmp))      # HOME=/nonexistent, no XDG
    private = tmp / f"soft_dosmc_ros-{UID}"
    assert first["source"] == "tmp" and first["root"] == str(private / "numba")
    assert stat.S_IMODE(private.stat().st_mode) == 0o700 and private.stat().st_uid == UID
    assert any(p.suffix == ".nbc" for p in _cache_files(private))
    second = run_child(sandbox, "probe", TMPDIR=str(tmp))
    _assert_loaded(second, ("_jit_probe.caller",))


MARKER_CHILD = r"""
import json, sys
from soft_dosmc_ros.core import jit
before = sorted(jit.warmed_keys())
if len(sys.argv) > 1:
    jit.mark_warm(sys.argv[1:])
print(json.dumps({"marker": str(jit.warm_marker()), "before": before,
                  "after": sorted(jit.warmed_keys()), "numba": "numba" in sys.modules}))
"""


def test_the_warm_marker_follows_the_sources_and_costs_no_numba(sandbox):
    xdg = _user_dir(sandbox / "xdg")

    def child(*keys):
        env = {"PATH": os.environ.get("PATH", "/usr/bin:/bin"), "PYTHONPATH": str(sandbox / "pkg"),
               "HOME": "/nonexistent", "XDG_CACHE_HOME": str(xdg), "PYTHONDONTWRITEBYTECODE": "1"}
        cmd = [sys.executable, "-c", MARKER_CHILD, *keys]
        if AS_ROOT:
            cmd = [SETPRIV, f"--reuid={NOBODY}", f"--regid={NOBODY}", "--clear-groups",
                   "--inh-caps=-all,+dac_read_search", "--ambient-caps=+dac_read_search", *cmd]
        proc = subprocess.run(cmd, cwd=str(sandbox), env=env, capture_output=True, text=True,
                              timeout=60)
        assert proc.returncode == 0, proc.stderr
        return json.loads(proc.stdout)

    first = child("scenario:a", "scenario:b")
    assert first["before"] == [] and first["after"] == ["scenario:a", "scenario:b"]
    assert first["numba"] is False
    assert Path(first["marker"]).parent == xdg / "soft_dosmc_ros" / "numba"
    assert child()["after"] == ["scenario:a", "scenario:b"]          # read back, unchanged
    _append_comment(sandbox / "pkg" / "soft_dosmc_ros" / "core" / "simulation" / "metrics.py")
    changed = child("scenario:a")
    assert changed["marker"] != first["marker"] and changed["before"] == []
    assert changed["after"] == ["scenario:a"]
    assert not Path(first["marker"]).exists(), "the marker of the old sources is removed"


@pytest.mark.skipif(not AS_ROOT, reason="needs a directory owned by another user")
def test_a_temp_dir_owned_by_someone_else_is_refused(sandbox):
    tmp = _user_dir(sandbox / "tmp2", 0o755)
    planted = tmp / f"soft_dosmc_ros-{UID}"
    planted.mkdir()
    planted.chmod(0o777)                         # root's, writable by all: not to be trusted
    result = run_child(sandbox, "probe", TMPDIR=str(tmp))
    assert result["source"] == "disabled" and result["root"] is None
    assert "not cached" in result["stderr"] and "NUMBA_CACHE_DIR" in result["stderr"]
    assert result["values"]["probe"] == 2.0 * 1.5 + 1.0
    assert not _cache_files(planted)
