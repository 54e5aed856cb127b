"""Recording: the rosbag2-style MCAP codec, the recorder node and the replay node."""
