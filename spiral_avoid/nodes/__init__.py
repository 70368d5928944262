"""Thin rclpy adapters around the core, one module per executable."""
