"""nuScenes sensor channel names (the calibrated_sensor / sample_data vocabulary). No numpy: the command
line lists them in its help."""

LIDAR_CHANNEL = "LIDAR_TOP"
RADAR_CHANNELS: tuple[str, ...] = (
    "RADAR_FRONT",
    "RADAR_FRONT_LEFT",
    "RADAR_FRONT_RIGHT",
    "RADAR_BACK_LEFT",
    "RADAR_BACK_RIGHT",
)
