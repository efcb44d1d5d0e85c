"""The dVRK over CRTK topics, reached through zenoh-bridge-ros2dds (driver ``"crtk_zenoh"``, to
come). ``cdr``: the ROS 2 CDR codec for its messages; ``bench``: the codec's timing."""
