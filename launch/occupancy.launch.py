"""Launch occupancy_node with the installed parameter file; remap ``points`` to your driver's topic.

    ros2 launch occmae_ros occupancy.launch.py points:=/velodyne_points
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description():
    params = os.path.join(get_package_share_directory("occmae_ros"), "config", "occupancy_node.yaml")
    return LaunchDescription([
        DeclareLaunchArgument("points", default_value="/points", description="input PointCloud2 topic"),
        Node(package="occmae_ros", executable="occupancy_node", name="occupancy_node", output="screen",
             parameters=[params], remappings=[("points", LaunchConfiguration("points"))]),
    ])
