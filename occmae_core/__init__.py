"""occmae_core: the Occupancy-MAE method and its data, usable without ROS."""

__version__ = "0.1.0"
