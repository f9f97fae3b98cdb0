"""rclpy nodes of soft_dosmc_ros: one module per node plus ``common`` and ``conversions``.

This ``__init__`` deliberately imports nothing from ROS so that tools (the test harness, shell
scripts through ``python -c``) can resolve node executables without paying for rclpy.

Executable resolution (the rule ``scripts/lib.sh::sdr_resolve`` mirrors in bash):

1. ``<prefix>/lib/soft_dosmc_ros/<name>`` for each prefix of ``AMENT_PREFIX_PATH`` (colcon
   install or a system install: what ``ros2 run soft_dosmc_ros <name>`` would start);
2. ``<venv>/bin/<name>`` (``pip install .`` puts console scripts there);
3. ``<name>`` on ``PATH``;
4. ``[sys.executable, "-m", module]`` when ``name`` is in ``modules`` (a source checkout that
   is not installed at all).

Unlike ``ros2 run`` this returns the node process itself, so signals reach the node directly
(``ros2 run`` does not forward SIGTERM).
"""
from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path
from typing import Mapping, Optional

PACKAGE = "soft_dosmc_ros"

#: executable name -> module with a ``main()``; used as the last-resort fallback.
NODE_MODULES: dict[str, str] = {
    "demo_echo_node": "soft_dosmc_ros.nodes.demo_echo_node",
    "recorder_node": "soft_dosmc_ros.nodes.recorder_node",
    "bag_replay_node": "soft_dosmc_ros.nodes.bag_replay_node",
    "vtem_driver_node": "soft_dosmc_ros.nodes.vtem_driver_node",
    "ik_node": "soft_dosmc_ros.nodes.ik_node",
    "observer_node": "soft_dosmc_ros.nodes.observer_node",
    "controller_node": "soft_dosmc_ros.nodes.controller_node",
    "pressure_node": "soft_dosmc_ros.nodes.pressure_node",
    "chain_container": "soft_dosmc_ros.nodes.chain_container",
    "reference_node": "soft_dosmc_ros.nodes.reference_node",
    "sim_plant_node": "soft_dosmc_ros.nodes.sim_plant_node",
    "shape_viz_node": "soft_dosmc_ros.nodes.shape_viz_node",
    "excitation_node": "soft_dosmc_ros.nodes.excitation_node",
}


def _is_executable(path: Path) -> bool:
    return path.is_file() and os.access(path, os.X_OK)


def resolve_executable(name: str, modules: Optional[Mapping[str, str]] = None,
                       env: Optional[Mapping[str, str]] = None) -> list[str]:
    """Command (argv prefix) that starts executable ``name`` of this package.

    ``modules`` defaults to :data:`NODE_MODULES`; ``env`` defaults to ``os.environ``.
    Raises ``FileNotFoundError`` listing every place searched.
    """
    # The running interpreter's prefix counts only for the real environment: an explicit
    # ``env`` describes another machine state completely.
    own_prefix = [sys.prefix] if env is None else []
    env = os.environ if env is None else env
    modules = NODE_MODULES if modules is None else modules
    searched: list[str] = []
    for prefix in filter(None, env.get("AMENT_PREFIX_PATH", "").split(os.pathsep)):
        candidate = Path(prefix) / "lib" / PACKAGE / name
        searched.append(str(candidate))
        if _is_executable(candidate):
            return [str(candidate)]
    venvs = [env.get("VIRTUAL_ENV", ""), *own_prefix]
    for venv in dict.fromkeys(filter(None, venvs)):
        candidate = Path(venv) / "bin" / name
        searched.append(str(candidate))
        if _is_executable(candidate):
            return [str(candidate)]
    on_path = shutil.which(name, path=env.get("PATH"))
    searched.append(f"PATH ({name})")
    if on_path:
        return [on_path]
    if name in modules:
        return [sys.executable, "-m", modules[name]]
    raise FileNotFoundError(f"executable {name!r} of {PACKAGE} not found; searched: "
                            + ", ".join(searched))

