"""Recording: the rosbag2-style MCAP codec, the recorder node, the replay node and the
recovery of a file whose recorder was killed (recover.py)."""
