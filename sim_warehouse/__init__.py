"""The simulated warehouse (layer 0): the world every other layer reads; imports nothing of ours.

    config   WarehouseConfig, Layout, RobotType: layout (eqs 2-5), fleet, rates; presets
    layout   travel in the warehouse of Fig. 2: shortest routes (eqs 2 and 4), their means
    kinds    IDLE, STORAGE, RETRIEVAL, N_ACTIONS: the per-robot actions, defined once
    queues   TaskQueues: the two FCFS queues (eq 10) and the over-assignment rule
    view     SlotView, RobotArrays, build_view, action_mask: what a policy sees
    engine   BatchEngine: N warehouses stepped together with numpy, one slot at a time
    world    SimWorld: one warehouse as the node runs it (checks assignments); Report, QueueStats
    theory   queueing theory: the paper's formulas (eqs 1, 3, 5-8) beside exact values
    stats    mean_ci, batch_means_ci: confidence intervals for simulation output
    state_file  checkpoint files: named arrays + JSON, atomic writes, no pickle; RNG states

node.py is the sim_warehouse node (layer 3): SimWorld on ROS 2.
"""
