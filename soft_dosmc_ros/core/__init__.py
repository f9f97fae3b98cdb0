"""The numerical core: numpy and scipy only (never rclpy, rosbags or message packages)."""
