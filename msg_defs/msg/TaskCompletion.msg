# A task a robot finished during the previous slot.

uint64 task_id
uint8 kind                 # TaskArrival.KIND_*
uint16 robot_id
float32 service_s          # route time plus pick-and-place time [s]
float32 wait_s             # time the task waited in its queue before dispatch [s]
