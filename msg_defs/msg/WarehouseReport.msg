# Everything the WMS needs to decide slot `slot`, in one message (DDS does not
# order messages across topics, so one slot's facts are never split).
# header.stamp is the simulated time of the decision; header.frame_id the warehouse name.

std_msgs/Header header
uint64 slot                     # decision slot number, from 0, one per slot_s of simulated time
uint16 warehouse_id             # 1-based warehouse number m
float32 slot_s                  # slot length [s]
TaskArrival[] arrivals          # tasks that arrived during the previous slot
TaskArrival[] waiting           # every waiting task, FCFS order within each kind, arrivals included:
                                # lets a WMS that missed a report or restarted rebuild its queues
TaskCompletion[] completions    # tasks finished during the previous slot
RobotStatus[] robots            # every robot, in fleet order
uint32 queue_storage            # waiting storage tasks after the arrivals (the sim's own count)
uint32 queue_retrieval          # waiting retrieval tasks after the arrivals

# Counters since start, so a lost report or a rejected assignment stays visible.
uint64 rejected_assignments     # assignments refused (busy or unknown robot, task not waiting, wrong slot)
uint64 missed_slots             # lockstep slots that timed out without assignments
string[] rejection_reasons      # why assignments for the previous slot were refused, one per refusal
                                # (at most sim_warehouse.world.MAX_REASONS; the rest are counted only)
# Messages, not assignments: a refused AssignmentArray may hold no assignment at all.
uint64 refused_decisions        # AssignmentArrays refused whole: malformed, for another slot, or a
                                # second one for a slot (their assignments count in rejected_assignments)
uint64 extra_publisher_slots    # slots during which report or assignments had more than one publisher:
                                # only this sim and its WMS should publish them (a peer injecting?)
