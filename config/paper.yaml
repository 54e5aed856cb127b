# The paper's setting (Table II and section IV-A) as DESIGN section 2 reads it.
# A ROS 2 parameter file: `./wms run fed_wms sim_warehouse --ros-args -r __ns:=/warehouse_1
# --params-file config/paper.yaml` gives that node the shared section and its own.
# Units: metres, seconds, metres per second, tasks per minute.
/**:
  ros__parameters:
    layout:
      P: 10              # rows of blocks
      Q: 20              # columns of blocks
      R: 2               # racks in a row of a block
      S: 2               # racks in a column of a block (lost in Table II's extraction; inferred)
      aisle_m: 2.0
      rack_length_m: 2.4
      rack_width_m: 1.2
    robot_types:
      AGV: {speed_factor: 1.0, pick_place_s: 0.0}
      AMR: {speed_factor: 0.8, pick_place_s: 0.0}
      cobot: {speed_factor: 0.5, pick_place_s: 0.0}
    fleet:
      types: [AGV, AMR, cobot]
      counts: [4, 3, 3]
    slot_s: 5.0
    episode_slots: 720   # one simulated hour per episode
    service_model: route
    # WMS
    policy: fcfs_fastest
    observation: paper
    reward:
      kind: paper        # eq 11: k1 (I + O) + k2 / Q
      k1: 1.0
      k2: 1.0
# Training rates "3, 4 and 5 tasks per minute" read as lambda = lambda_I + lambda_O, split evenly.
/warehouse_1/**:
  ros__parameters:
    warehouse_id: 1
    max_speed_mps: 1.5
    rate_storage_per_min: 1.5
    rate_retrieval_per_min: 1.5
    seed: 1
/warehouse_2/**:
  ros__parameters:
    warehouse_id: 2
    max_speed_mps: 2.5
    rate_storage_per_min: 2.0
    rate_retrieval_per_min: 2.0
    seed: 2
/warehouse_3/**:
  ros__parameters:
    warehouse_id: 3
    max_speed_mps: 3.0
    rate_storage_per_min: 2.5
    rate_retrieval_per_min: 2.5
    seed: 3
