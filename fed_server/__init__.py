"""Federation (paper section III-C, Alg. 2): the pure core of the federated server and client.

    weights      ModelWeights (one wms_msgs/ModelWeights as plain data), its digest,
                 Architecture, agent_weights / load_weights for the PPO agent
    aggregation  aggregate(updates, rule): mean (eq 18), sample_weighted, median, trimmed_mean
    signing      Ed25519 keys, key ids, allow-lists, key files (`./wms keys`)
    validation   Rejection, REJECTION_CODES, check_update: every check an update must pass
    rounds       FedServerCore: selection, deadline, aggregation, checkpoints (clock injected)
    client       FedClient, make_update, check_global: the WMS side

No module here imports rclpy; node.py adapts the core to ROS messages.
"""
