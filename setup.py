"""One ament_python package, ``occmae_ros``, that installs both ``occmae_core`` and ``occmae_ros``."""
from setuptools import find_packages, setup

PACKAGE = "occmae_ros"

setup(
    name=PACKAGE,
    version="0.1.0",
    description="Occupancy-MAE for ROS 2: LiDAR pretraining from bags and an online occupancy node",
    license="Apache-2.0",
    python_requires=">=3.10",
    packages=find_packages(include=["occmae_core", "occmae_core.*", "occmae_ros", "occmae_ros.*"]),
    package_data={"occmae_ros": ["checkpoints/*.pth", "config/*.xml"], "occmae_core": ["model/native/*.cpp"]},
    include_package_data=True,
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", ["config/occupancy_node.yaml"]),
        (f"share/{PACKAGE}/launch", ["launch/occupancy.launch.py"]),
    ],
    # torch and spconv come first, by hand (a CPU or CUDA build of one's choice); requirements.txt pins the rest
    install_requires=["numpy", "rosbags>=0.11", "mcap>=1.2", "mcap-ros1-support", "mcap-ros2-support", "zstandard",
                      "pyyaml", "tqdm", "pillow", "matplotlib", "kiss-icp", "pypcd4"],
    extras_require={"test": ["pytest", "hypothesis", "scipy", "pyoctomap"]},
    zip_safe=True,
    entry_points={
        "console_scripts": [
            "occmae = occmae_core.cli:main",
            "occupancy_node = occmae_ros.occupancy_node:main",
            "bag_player = occmae_ros.bag_player:main",
            "local_map_node = occmae_ros.local_map_node:main",
        ],
    },
)
