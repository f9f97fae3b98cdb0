"""ament_python package setup for soft_dosmc_ros.

rclpy and the message packages are deliberately *not* install requirements: on a ROS 2 Jazzy
install they come from the system (``source /opt/ros/jazzy/setup.bash``). In a plain virtual
environment the ``ros`` extra pulls the PyPI wheels of the same packages.
"""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "soft_dosmc_ros"

# Executable name -> "module:function". Each is installed to lib/<pkg> by colcon (setup.cfg)
# and to the venv's bin/ by pip, so `ros2 run soft_dosmc_ros <name>` and a bare `<name>` work.
EXECUTABLES = {
    "soft-dosmc": "soft_dosmc_ros.cli.main:main",
    "demo_echo_node": "soft_dosmc_ros.nodes.demo_echo_node:main",
    "ik_node": "soft_dosmc_ros.nodes.ik_node:main",
    "observer_node": "soft_dosmc_ros.nodes.observer_node:main",
    "controller_node": "soft_dosmc_ros.nodes.controller_node:main",
    "pressure_node": "soft_dosmc_ros.nodes.pressure_node:main",
    "chain_container": "soft_dosmc_ros.nodes.chain_container:main",
    "reference_node": "soft_dosmc_ros.nodes.reference_node:main",
    "sim_plant_node": "soft_dosmc_ros.nodes.sim_plant_node:main",
    "recorder_node": "soft_dosmc_ros.nodes.recorder_node:main",
    "bag_replay_node": "soft_dosmc_ros.nodes.bag_replay_node:main",
    "vtem_driver_node": "soft_dosmc_ros.nodes.vtem_driver_node:main",
    "vtem_emulator": "soft_dosmc_ros.drivers.vtem.emulator:main",
    "shape_viz_node": "soft_dosmc_ros.nodes.shape_viz_node:main",
    "excitation_node": "soft_dosmc_ros.nodes.excitation_node:main",
}

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", sorted(glob("config/*.yaml"))),
        (f"share/{PACKAGE}/config/rviz", sorted(glob("config/rviz/*"))),
        (f"share/{PACKAGE}/config/foxglove", sorted(glob("config/foxglove/*"))),
        (f"share/{PACKAGE}/scripts", sorted(glob("scripts/*.sh"))),
    ],
    python_requires=">=3.10",
    install_requires=["numpy>=1.24", "scipy>=1.10", "numba>=0.59", "pyyaml>=6.0", "rosbags>=0.10", "mcap>=1.1",
                      "matplotlib>=3.6", "tqdm>=4.60"],
    extras_require={
        "ros": ["ros-jazzy-rclpy[fastrtps]", "ros-jazzy-common-interfaces"],
        # the test extra carries dask's scheduler too: the sweep's tests run a LocalCluster
        "test": ["pytest>=7", "hypothesis>=6.80", "colcon-common-extensions", "pymodbus>=3.6,<4",
                 "distributed>=2023.1"],
        "hardware": ["pymodbus>=3.6,<4"],
        # `soft-dosmc sweep --scheduler tcp://HOST:PORT`; every dask worker needs it too
        "sweep": ["distributed>=2023.1"],
    },
    # numba reads the kernels' source files (cache stamps, the dependency digest of
    # core/jit.py), so the package must be installed as plain files, never as a zipped egg
    zip_safe=False,
    maintainer="soft_dosmc_ros developers",
    maintainer_email="dev@soft-dosmc-ros.invalid",
    description="DOSMC shape control of pneumatic soft arms (Delta-parameterized PCC) as rclpy nodes",
    license="Apache-2.0",
    entry_points={"console_scripts": [f"{name} = {target}" for name, target in EXECUTABLES.items()]},
)
