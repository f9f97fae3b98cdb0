"""The numerical core: numpy, scipy and numba only (never rclpy, rosbags or message packages).

This package file imports nothing: ``core.errors``, ``core.config`` and ``core.params`` are
read by processes that need no kernel (the recorder, the VTEM driver, the bag tools), and
importing numba would cost each of them about 100 MB of resident memory. The kernels and
their cache are described in ``core/jit.py``.
"""
