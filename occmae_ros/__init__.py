"""Thin rclpy adapters of occmae: the occupancy node, message conversions, a bag player."""
