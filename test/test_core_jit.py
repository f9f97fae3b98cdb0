"""core/jit.py without compiling anything: its import scanner (the cache's dependency digest)
finds exactly the core files that Python's own parser finds imported, for every file of the
core and for the awkward spellings; importing jit.py costs no numba."""
from __future__ import annotations

import ast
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
