"""The action kinds, defined once: what a free robot does in a slot.

STORAGE and RETRIEVAL equal wms_msgs/TaskArrival.KIND_STORAGE / KIND_RETRIEVAL, so a task's
kind travels over ROS unchanged; IDLE is the third per-robot action (no task).
"""

IDLE, STORAGE, RETRIEVAL = 0, 1, 2
N_ACTIONS = 3  # per free robot: IDLE, STORAGE, RETRIEVAL
KIND_NAMES = {STORAGE: "storage", RETRIEVAL: "retrieval"}
