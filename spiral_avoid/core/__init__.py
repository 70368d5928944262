"""The paper's mathematics as pure Python (numpy, casadi); never imports rclpy."""
