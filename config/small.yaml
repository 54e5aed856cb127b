# A small warehouse whose scheduling MDP `./wms optimal` solves exactly (one warehouse,
# three robots, exponential service): the optimum that heuristics and PPO are measured
# against. Same format as config/paper.yaml.
# Units: metres, seconds, metres per second, tasks per minute.
/**:
  ros__parameters:
    layout:
      P: 4               # rows of blocks
      Q: 5               # columns of blocks
      R: 2
      S: 2
      aisle_m: 2.0
      rack_length_m: 2.4
      rack_width_m: 1.2
    # Speeds 1 : 0.5 : 0.1. With the cobot at 0.2 the fastest free robot rule is exactly
    # optimal in this model (slotted loads 0.53-0.83); at 0.1, ten times slower than the
    # AGV, the optimum differs: it leaves the cobot idle while few tasks wait.
    robot_types:
      AGV: {speed_factor: 1.0, pick_place_s: 0.0}
      AMR: {speed_factor: 0.5, pick_place_s: 0.0}
      cobot: {speed_factor: 0.1, pick_place_s: 0.0}
    fleet:
      types: [AGV, AMR, cobot]     # fastest first: the queues grant requests in fleet order
      counts: [1, 1, 1]
    slot_s: 10.0         # a decision every 10 s: the AGV's mean task lasts 3.5 slots
    episode_slots: 720   # two simulated hours per episode
    service_model: exponential     # memoryless service: the engine is a finite MDP
    # WMS
    policy: fcfs_fastest
    observation: paper
    reward:
      kind: paper
      k1: 1.0
      k2: 1.0
# lambda = 1.8 tasks/min. Mean services 34.8, 69.6 and 348 s (mean route 52.2 m): the slotted
# load, arrivals per slot over sum_k P(robot k finishes within a slot), is rho = 0.73
# (`./wms optimal` prints it; `./wms analyze --preset small` gives the continuous 0.65).
/warehouse_1/**:
  ros__parameters:
    warehouse_id: 1
    max_speed_mps: 1.5
    rate_storage_per_min: 0.9
    rate_retrieval_per_min: 0.9
    seed: 1
