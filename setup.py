"""ament_python package `avic`: works with `colcon build` (ros2 run) and with `pip install -e .`."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = "avic"

# Every runtime dependency, with loose lower bounds (requirements.txt pins the ROS wheels for the
# scripts and says why each is there; test/test_packaging.py checks the two name the same set).
# scipy: `avic tune-pid` (SLSQP) only, a shipped command; the rest of avic runs without it.
INSTALL_REQUIRES = [
    "setuptools",  # ament_python's convention (colcon build); not imported at run time
    "numpy>=1.26",
    "scipy>=1.11",
    "numba>=0.68",
    "PyYAML>=6.0",
    "matplotlib>=3.8",
    "tqdm>=4.66",
    "ros-jazzy-rclpy[fastrtps]>=7.1.6",
    "ros-jazzy-common-interfaces>=5.3.6",
    "python-can>=4.6",
    "canopen>=2.4",
    "msgpack>=1.0",
    "mcap>=1.2",
    "mcap-ros2-support>=0.5",
    "dask[distributed]>=2024.8",
    "pyarrow>=15",
    "bokeh>=3.1",
    "foxglove-sdk>=0.30",
]

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=["avic_control*", "avic_ros*", "avic_sim*", "avic_hw_bridge*", "avic_bringup*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml") + glob("config/*.xml") + glob("config/*.json")),
        (f"share/{PACKAGE}/config/scenarios", glob("config/scenarios/*.yaml")),
    ],
    install_requires=INSTALL_REQUIRES,
    zip_safe=True,
    maintainer="avic developers",
    maintainer_email="avic@example.com",
    description="Adaptive variable impedance force tracking on a redundant planar arm (ROS 2 Jazzy).",
    license="Apache-2.0",
    tests_require=["pytest"],
    entry_points={
        "console_scripts": [
            "avic = avic_bringup.cli:main",
            "plant_sim = avic_sim.nodes.plant_sim:main",
            "ft_sensor_driver = avic_hw_bridge.nodes.ft_sensor_driver:main",
            "impedance_controller = avic_ros.nodes.impedance_controller:main",
            "ik_resolver = avic_ros.nodes.ik_resolver:main",
            "servo_bridge = avic_hw_bridge.nodes.servo_bridge:main",
            "drive_emulator = avic_hw_bridge.nodes.drive_emulator:main",
            "recorder = avic_sim.nodes.recorder:main",
            "live_view = avic_sim.nodes.live_view:main",
            "control_chain = avic_bringup.control_chain:main",
            "avic_lifecycle = avic_ros.lifecycle:main",
        ],
    },
)
