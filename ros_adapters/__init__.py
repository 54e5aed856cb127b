"""Layer 3, the ROS adapters: rclpy and wms_msgs <-> the cores' types. Imported by the node
files (sim_warehouse/node.py, wms_scheduler/node.py and node_federation.py, fed_server/node.py)
and the tools, never by a core module.

    qos          the graph's QoS profiles, each with the reason for its depth
    params       declare parameters from the cores' defaults; one set-parameters check
    node_main    run_node: rclpy up, run, down, and the exit code the launcher reads
    once_logger  OnceLogger: log the first problem of each kind, count them all
    convert      WarehouseReport / AssignmentArray / QueueState <-> sim_warehouse types
    convert_fed  FedRound / ModelWeights <-> fed_server types
"""
