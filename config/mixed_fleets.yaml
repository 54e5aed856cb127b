# Three warehouses of different fleet sizes (6, 10 and 14 robots, mixed types) on the paper's
# layout: the setting of a per-robot agent (`--network per_robot --observation per_robot`),
# whose weights do not depend on the fleet size, so all three federate into one model.
# Same format as config/paper.yaml. Units: metres, seconds, metres per second, tasks per minute.
/**:
  ros__parameters:
    layout:
      P: 10
      Q: 20
      R: 2
      S: 2
      aisle_m: 2.0
      rack_length_m: 2.4
      rack_width_m: 1.2
    robot_types:
      AGV: {speed_factor: 1.0, pick_place_s: 0.0}
      AMR: {speed_factor: 0.8, pick_place_s: 0.0}
      cobot: {speed_factor: 0.5, pick_place_s: 0.0}
    slot_s: 5.0
    episode_slots: 720
    service_model: route
    # WMS
    policy: fcfs_fastest
    observation: per_robot
    reward:
      kind: paper
      k1: 1.0
      k2: 1.0
# Fleets listed fastest first (the queues grant requests in fleet order). Rates give
# rho = lambda / sum_k mu_k of 0.65 in each (`./wms analyze --preset mixed_fleets`).
/warehouse_1/**:
  ros__parameters:
    warehouse_id: 1
    max_speed_mps: 1.5
    fleet:
      types: [AGV, AMR, cobot]
      counts: [2, 2, 2]
    rate_storage_per_min: 0.95
    rate_retrieval_per_min: 0.95
    seed: 1
/warehouse_2/**:
  ros__parameters:
    warehouse_id: 2
    max_speed_mps: 2.0
    fleet:
      types: [AGV, AMR, cobot]
      counts: [4, 3, 3]
    rate_storage_per_min: 2.2
    rate_retrieval_per_min: 2.2
    seed: 2
/warehouse_3/**:
  ros__parameters:
    warehouse_id: 3
    max_speed_mps: 2.5
    fleet:
      types: [AGV, AMR, cobot]
      counts: [3, 5, 6]
    rate_storage_per_min: 3.45
    rate_retrieval_per_min: 3.45
    seed: 3
