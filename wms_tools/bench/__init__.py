"""Benchmarks of ./wms bench: the engine and PPO beside their peers, the federation over ROS."""
