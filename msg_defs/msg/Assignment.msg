# One robot takes one waiting task.

uint16 robot_id
uint64 task_id
uint8 kind                 # TaskArrival.KIND_*
