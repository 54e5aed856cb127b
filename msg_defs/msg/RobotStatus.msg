# Status of one robot at the decision time of a slot.

# robot_type: the paper's three kinds of heterogeneous robot.
uint8 TYPE_AGV=0
uint8 TYPE_AMR=1
uint8 TYPE_COBOT=2

# state
uint8 STATE_FREE=0
uint8 STATE_BUSY=1

# position_kind: a robot stands at the stations' corner or at a block of racks.
uint8 POSITION_STATION=0
uint8 POSITION_BLOCK=1

uint16 robot_id            # 0-based index in the warehouse's fleet
uint8 robot_type           # TYPE_*
uint8 state                # STATE_*
float32 speed_mps          # travel speed [m/s]
float32 pick_place_s       # pick-and-place time added to every task [s]
float32 remaining_s        # service time left on the current task [s]; 0 when free
uint64 task_id             # task in service; 0 when free (task ids start at 1)
uint8 position_kind        # POSITION_*; for a busy robot, where its current task ends
uint16 block_row           # i in 1..P when at a block, else 0
uint16 block_col           # j in 1..Q when at a block, else 0
