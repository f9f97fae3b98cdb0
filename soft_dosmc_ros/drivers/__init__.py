"""Real hardware protocols and their emulators (no rclpy in here).

``vtem``: the Festo VTEM motion terminal (proportional pressure regulation over Modbus TCP).
"""
