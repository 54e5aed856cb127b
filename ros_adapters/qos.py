"""The graph's QoS profiles (DESIGN section 3), chosen once for every node."""

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

#: report, assignments, queue: reliable, and deep: a reliable writer drops a sample for a
#: reader that has not acknowledged it once `depth` newer ones are sent, so the depth is how
#: far a busy recorder may fall behind (about 3 s of lockstep) before it loses messages.
SLOT_TOPICS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)

#: /fed/round and /fed/global_weights: the latest one reaches late joiners.
LATCHED = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                     reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)

#: /fed/local_weights: reliable. On a keyless topic a reader's KEEP_LAST depth is shared by
#: all writers, so it must hold every warehouse's update of a round arriving at once (with
#: depth 10, 30 warehouses lost half their updates silently: ./wms bench --only fed).
FED_UPDATES = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=256,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
