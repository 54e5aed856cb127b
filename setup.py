"""ament_python package fed_wms; metadata, packages and executables are in setup.cfg."""

from glob import glob

from setuptools import setup

PACKAGE = "fed_wms"

setup(
    data_files=[
        # The ament index marker and package.xml are how ros2 run / colcon find the package.
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", sorted(glob("config/*.yaml"))),
    ],
)
