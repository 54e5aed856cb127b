# The WMS's decision for one slot. Free robots not listed stay idle this slot.
# header.stamp is the simulated time of the report it answers.

std_msgs/Header header
uint64 slot                # must equal the slot of the report it answers
uint16 warehouse_id
Assignment[] assignments
