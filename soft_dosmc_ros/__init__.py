"""soft_dosmc_ros: saturated DOSMC shape control of pneumatic soft arms, as rclpy nodes."""

__version__ = "0.1.0"
