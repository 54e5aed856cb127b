# A storage or retrieval task that arrived and now waits in its FCFS queue.

uint8 KIND_STORAGE=1       # carry an item from the picking station to its block
uint8 KIND_RETRIEVAL=2     # fetch an item from its block to the delivery station

uint64 task_id             # unique within a warehouse and run, starting at 1
uint8 kind                 # KIND_*
uint16 block_row           # item location: block row i in 1..P
uint16 block_col           # item location: block column j in 1..Q
builtin_interfaces/Time arrival_stamp   # simulated time of arrival
