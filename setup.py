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
            "spiral-avoid-demo = spiral_avoid.demo:main",
            "spiral-avoid-bench-vpc = spiral_avoid.bench.vpc:main",
        ],
    },
)
