"""rosbag2 (MCAP, sqlite3) reading and writing without ROS.

Nothing in this package imports ``rclpy``: bags written by ``ros2 bag record`` on a robot can be
analysed on a laptop with only ``rosbags``, ``mcap`` and ``numpy`` installed, and offline
tools can write bags that ``ros2 bag play`` on Jazzy accepts.

- :mod:`.writer`: :class:`BagWriter`, a Jazzy-looking MCAP bag writer (raw CDR or message
  objects, receive and publish time, offered QoS per topic).
- :mod:`.message_factories`: build rosbags message objects of the project's message types.
- :mod:`.reader`: :func:`open_bag` (topics, raw and decoded iteration, recovery of bags from
  killed writers) and :func:`read_mocap` / :func:`mocap_from_bag` (segment pose series).
- :mod:`.info`: :func:`bag_info`, :func:`format_bag_info`, :func:`bag_info_command`.
"""

from .errors import BagError
from .info import bag_info, bag_info_command, format_bag_info
from .reader import (Bag, MocapSeries, MocapSource, RawMessage, TopicSummary, mocap_from_bag,
                     open_bag, read_mocap)
from .writer import BagWriter, TopicHandle, offered_qos

__all__ = [
    "Bag",
    "BagError",
    "BagWriter",
    "MocapSeries",
    "MocapSource",
    "RawMessage",
    "TopicHandle",
    "TopicSummary",
    "bag_info",
    "bag_info_command",
    "format_bag_info",
    "mocap_from_bag",
    "offered_qos",
    "open_bag",
    "read_mocap",
]
