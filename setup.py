"""ament_python packaging for spiral_avoid (one console script per executable)."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "spiral_avoid"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/params", glob("params/*.yaml")),
        (f"share/{PACKAGE}/msg_defs", glob("msg_defs/*.msg")),
    ],
    package_data={PACKAGE: ["py.typed"]},
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="spiral_avoid maintainers",
    maintainer_email="maintainers@spiral-avoid.dev",
    description="Vision-based collision avoidance with spherical visual predictive control.",
    license="Apache-2.0",
    tests_require=["pytest"],
    entry_points={
        "console_scripts": [
            # ROS executables: ros2 run spiral_avoid <name>
            "feature_ingest = spiral_avoid.nodes.feature_ingest:main",
            "avoidance_decision = spiral_avoid.nodes.avoidance_decision:main",
            "vpc_controller = spiral_avoid.nodes.vpc_controller:main",
            "resolution_supervisor = spiral_avoid.nodes.resolution_supervisor:main",
            "mavlink_bridge = spiral_avoid.nodes.mavlink_bridge:main",
            "quadrotor_sim = spiral_avoid.nodes.quadrotor_sim:main",
            "container = spiral_avoid.nodes.container:main",  # several nodes in one process (--nodes a,b)
            "recorder = spiral_avoid.bags.recorder:main",
            # user tools
            "spiral-avoid-launch = spiral_avoid.launch:main",
            "spiral-avoid-campaign = spiral_avoid.campaign.cli:main",
            "spiral-avoid-replay = spiral_avoid.bags.replay:main",
            "spiral-avoid-demo = spiral_avoid.demo:main",
            "spiral-avoid-bench-vpc = spiral_avoid.bench.vpc:main",
        ],
    },
)
