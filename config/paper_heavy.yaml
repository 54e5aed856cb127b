# The paper's setting (Table II and section IV-A) as DESIGN section 2 reads it, at heavy load:
# the same layout, fleets and speeds as config/paper.yaml, only the arrival rates differ.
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
# Rates chosen for rho = lambda / mu of about 0.875 under the engine's route model
# (`./wms analyze --preset paper_heavy` shows rho, mu and the queue formulas): mu = sum of
# v_k / 141.3 m (the long-run mean route at 50/50) = 5.03, 8.38 and 10.06 tasks/min, so
# lambda = 0.875 mu, split evenly between storage and retrieval and rounded to 0.1/min:
# rho = 0.875, 0.883, 0.875 (0.87-0.89). The training rates of config/paper.yaml (3, 4, 5
# tasks/min) give rho = 0.60, 0.48, 0.50, where every sensible policy keeps the queue near 0.
# That rho is continuous-time. The engine frees a robot only at a decision, so a task holds
# it for ceil(X / slot_s) slots: with the 5 s slot a task takes about half a slot longer
# (AGVs of warehouse 2: 59.0 s against 56.5 s) and the effective load is rho = 0.894, 0.915,
# 0.913 (`./wms analyze --preset paper_heavy`, row "rho with the 5 s slot", JSON
# rho_slotted; sim_warehouse.theory.slotted_rho); with slot_s 0.25 s it is 0.875-0.884.
/warehouse_1/**:
  ros__parameters:
    warehouse_id: 1
    max_speed_mps: 1.5
    rate_storage_per_min: 2.2
    rate_retrieval_per_min: 2.2
    seed: 1
/warehouse_2/**:
  ros__parameters:
    warehouse_id: 2
    max_speed_mps: 2.5
    rate_storage_per_min: 3.7
    rate_retrieval_per_min: 3.7
    seed: 2
/warehouse_3/**:
  ros__parameters:
    warehouse_id: 3
    max_speed_mps: 3.0
    rate_storage_per_min: 4.4
    rate_retrieval_per_min: 4.4
    seed: 3
