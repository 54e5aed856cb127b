"""Tooling around the graph (layer 4): may import every layer; nothing imports it but ./wms
and the tests.

    cli          the commands of ./wms, one module per subcommand; COMMANDS (stdlib only)
    launch       workspace (set-up, stdlib only), graph (NodeSpec, Supervisor), keys (key files)
    recording    mcap_ros2 (the rosbag2-style MCAP codec), the recorder and replay nodes,
                 recover (a killed recorder's file made whole)
    bench        ./wms bench's measurements: peers (SimPy, Ciw), ppo (SB3), fed (over ROS)
    experiments  the paper's reproduction, its plots and report, the exact optimum
"""
