"""The numerical core stays free of ROS: nothing under soft_dosmc_ros/core imports rclpy,
rosbags, mcap or a message package, statically (the import statements) or at run time (what
importing every core module pulls into sys.modules). Its allowed third-party imports are
numpy, scipy and numba, and yaml in core/config.py alone (the one reader of parameter files)."""
from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

CORE = Path(__file__).resolve().parents[1] / "soft_dosmc_ros" / "core"
FORBIDDEN = ("rclpy", "rosbags", "mcap", "rosidl_runtime_py", "std_msgs", "sensor_msgs",
             "geometry_msgs", "diagnostic_msgs", "rosgraph_msgs", "rcl_interfaces", "tf2_msgs",
             "builtin_interfaces", "std_srvs", "pymodbus")
ALLOWED = {"numpy", "scipy", "numba", "__future__"}
#: third-party imports allowed in one file of the core only (path relative to core/)
ALLOWED_IN = {"config.py": {"yaml"}}


def _imported_roots(path: Path) -> set[str]:
    roots = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            roots.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            roots.add(node.module.split(".")[0])
    return roots


def test_core_source_imports_only_numpy_scipy_numba_and_stdlib():
    stdlib = set(sys.stdlib_module_names)
    offenders = {}
    for path in sorted(CORE.rglob("*.py")):
        rel = path.relative_to(CORE).as_posix()
        allowed = ALLOWED | ALLOWED_IN.get(rel, set())
        bad = {r for r in _imported_roots(path) if r not in allowed and r not in stdlib}
        if bad:
            offenders[rel] = sorted(bad)
    assert not offenders, (f"core imports outside numpy/scipy/numba/stdlib "
                           f"(yaml: config.py only): {offenders}")


def test_importing_the_core_loads_no_ros_module():
    modules = sorted("soft_dosmc_ros.core." + ".".join(p.relative_to(CORE).with_suffix("").parts)
                     for p in CORE.rglob("*.py") if p.name != "__init__.py")
    code = ("import importlib, sys\n"
            f"for m in {modules!r}: importlib.import_module(m)\n"
            f"bad = sorted(m for m in sys.modules if m.split('.')[0] in {FORBIDDEN!r})\n"
            "print(','.join(bad))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=str(CORE.parents[1]), check=True)
    assert out.stdout.strip() == "", f"importing the core loaded: {out.stdout.strip()}"
    assert len(modules) > 15


#: core modules that processes without kernels read (recorder, VTEM driver, bag tools)
KERNEL_FREE = ("soft_dosmc_ros.core", "soft_dosmc_ros.core.errors", "soft_dosmc_ros.core.config",
               "soft_dosmc_ros.core.params", "soft_dosmc_ros.core.jit",
               "soft_dosmc_ros.core.simulation.metrics")


def test_the_kernel_free_core_modules_load_no_numba():
    code = ("import importlib, sys\n"
            f"for m in {KERNEL_FREE!r}: importlib.import_module(m)\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('numba', 'llvmlite')))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=str(CORE.parents[1]), check=True)
    assert out.stdout.strip() == "[]", out.stdout
