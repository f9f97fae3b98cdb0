"""True plant, disturbances, emulated mocap, reference schedules, scenarios and the offline closed loop."""
