# The WMS's queue after its decision at slot `slot` (paper eq 10) and the reward (eq 11).

std_msgs/Header header
uint64 slot
uint16 warehouse_id
uint32 queue_storage       # Q_I waiting after this slot's dispatch
uint32 queue_retrieval     # Q_O waiting after this slot's dispatch
uint32 dispatched_storage  # I(t): storage tasks taken from the queue this slot
uint32 dispatched_retrieval  # O(t): retrieval tasks taken from the queue this slot
uint32 completed           # tasks the robots finished during the previous slot
uint32 free_robots         # robots free at the decision time
float64 reward             # reward of this slot (eq 11 unless configured otherwise)
uint32 episode             # episode number, from 0
float64 mean_queue         # mean of queue_storage + queue_retrieval over this episode so far
