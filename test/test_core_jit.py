"""core/jit.py without compiling anything: its import scanner (the cache's dependency digest)
finds exactly the core files that Python's own parser finds imported, for every file of the
core and for the awkward spellings; importing jit.py costs no numba."""
from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

from soft_dosmc_ros.core import jit

CORE = jit._CORE_DIR


def _imports_by_ast(text: str, package: list[str]) -> set[Path]:
    found = []
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, ast.ImportFrom):
            found += jit._resolve(package, node.module, node.level, [a.name for a in node.names])
        elif isinstance(node, ast.Import):
            for alias in node.names:
                found += jit._resolve(package, alias.name, 0, [])
    return set(found)


def test_the_scanner_agrees_with_the_parser_on_every_core_file():
    files = sorted(p.resolve() for p in CORE.rglob("*.py"))
    assert len(files) > 20
    for path in files:
        package = list(path.relative_to(CORE).parent.parts)
        assert set(jit._imports_of(path)) == _imports_by_ast(path.read_text(), package), path


def test_the_scanner_reads_the_awkward_spellings():
    source = textwrap.dedent("""
        from __future__ import annotations
        import numpy as np, soft_dosmc_ros.core.errors as errors
        from .. import (
            linalg,   # a submodule, on its own line
            jit as j,
        )
        from ..model import pcc
        from soft_dosmc_ros.core.actuation import regulator
        def lazy():
            from ..control.common import Reference  # noqa
    """)
    package = ["model"]                       # as if it were a module of core/model/
    found = set(jit._imports_in(source, package))
    names = {p.relative_to(CORE).as_posix() for p in found}
    assert {"errors.py", "linalg.py", "jit.py", "model/__init__.py", "model/pcc.py",
            "actuation/__init__.py", "actuation/regulator.py", "control/__init__.py",
            "control/common.py"} <= names, names
    assert found == _imports_by_ast(source, package)


def test_importing_jit_loads_no_numba_and_finds_its_cache():
    code = ("import sys\n"
            "from soft_dosmc_ros.core import jit\n"
            "print(jit.CACHE_SOURCE, jit.warm_marker() is not None, 'numba' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=str(CORE.parents[1]), check=True)
    source, has_marker, numba_loaded = out.stdout.split()
    assert source in ("in-tree", "NUMBA_CACHE_DIR", "XDG_CACHE_HOME", "tmp")
    assert has_marker == "True" and numba_loaded == "False"


#: A module of kernels for the child below: two alike sums, one compiled without numba's
#: runtime, and a kernel that says it allocates nothing but does.
_NO_NRT_MODULE = '''
import numpy as np
from soft_dosmc_ros.core.jit import kernel


@kernel(allocates=False)
def plain(x, out):
    part = x[1:]                      # slicing is fine without the runtime
    for i in range(part.shape[0]):
        out[i] += part[i]
    return part.shape[0]


@kernel
def counted(x, out):
    part = x[1:]
    for i in range(part.shape[0]):
        out[i] += part[i]
    return part.shape[0]


@kernel
def caller(n):
    x = np.arange(n) * 1.0
    out = np.zeros(n)
    return plain(x, out), out


@kernel(allocates=False)
def liar(n):
    scratch = np.empty(n)
    scratch[:] = 1.0
    return scratch[0]


@kernel
def honest(n):
    scratch = np.empty(n)
    scratch[:] = 1.0
    return scratch[0]
'''

_NO_NRT_CHILD = '''
import json, sys
import numpy as np
import probe_kernels as k
x = np.array([1.0, 2.0, 3.0])
out = np.zeros(3)
report = {"plain": k.plain(x, out), "out": out.tolist(), "counted": k.counted(x, out)}
count, filled = k.caller(4)
report["caller"] = [count, filled.tolist()]
refcounts = {}
for name in ("plain", "counted"):
    disp = getattr(k, name)
    ir = disp.inspect_llvm(disp.signatures[0])
    refcounts[name] = ir.count("NRT_incref") + ir.count("NRT_decref")
report["refcounts"] = refcounts
report["honest"] = k.honest(3)
try:
    k.liar(3)
    report["liar"] = "compiled"
except Exception as err:
    report["liar"] = str(err)
print(json.dumps(report))
'''


def test_a_kernel_that_allocates_nothing_compiles_without_reference_counting(tmp_path):
    # compiled in a fresh process with an empty cache (cached code cannot be inspected)
    (tmp_path / "probe_kernels.py").write_text(_NO_NRT_MODULE)
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "cache"),
               PYTHONPATH=os.pathsep.join([str(CORE.parents[1]), str(tmp_path)]))
    done = subprocess.run([sys.executable, "-c", _NO_NRT_CHILD], capture_output=True,
                          text=True, cwd=str(tmp_path), env=env, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    report = json.loads(done.stdout.splitlines()[-1])
    assert report["plain"] == 2 and report["out"] == [2.0, 3.0, 0.0]
    assert report["counted"] == 2
    assert report["caller"] == [3, [1.0, 2.0, 3.0, 0.0]]      # called from a kernel with NRT
    # the same body with the runtime counts its array arguments and slice; without, nothing
    assert report["refcounts"]["counted"] > 0
    assert report["refcounts"]["plain"] == 0
    # a kernel that allocates after all is refused when it compiles (numba's message names
    # the allocation: "Only accept returning of array passed ..." or "NRT required ..."),
    # while the same body with the runtime runs
    assert report["honest"] == 1.0
    assert report["liar"].startswith("Failed in nopython mode pipeline"), report["liar"]
