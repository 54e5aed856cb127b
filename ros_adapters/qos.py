"""The graph's QoS profiles (DESIGN section 3), chosen once for every node."""

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

#: report, assignments, queue: reliable, and deep: a reliable writer drops a sample for a
#: reader that has not acknowledged it once `depth` newer ones are sent, so the depth is how
#: far a busy recorder may fall behind (about 3 s of lockstep) before it loses messages.
SLOT_TOPICS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)

#: /fed/round and /fed/global_weights, /fed/status: the latest one reaches late joiners.
#: A writer's profile: it keeps the one sample a late joiner needs.
LATCHED = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                     reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)

#: The readers of LATCHED topics. On a keyless topic the reader's KEEP_LAST depth is shared
#: by all writers: at depth 1 one refused sample arriving before the callback took the
#: genuine one replaced it (a 50 Hz flood of junk globals made every round run into its
#: deadline; one replayed global made a WMS miss the genuine one). Refusing one takes about
#: a ms, but a busy WMS's federation thread may not run for a few hundred ms (the GIL, two
#: cores): at 16, a 50 Hz flood still overflowed a reader now and then. 64 holds over a
#: second of it, and bounds what junk can hold: 64 of FedRound's bounded size (2 kB) or of
#: ModelWeights' (1.1 MB: at most 70 MB, and only under a flood of the largest).
LATCHED_READER = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=64,
                            reliability=ReliabilityPolicy.RELIABLE,
                            durability=DurabilityPolicy.TRANSIENT_LOCAL)

#: The reader of /fed/round. FedRound is small (its bound is 2 kB), so depth costs little:
#: 1024 hold 20 s of a 50 Hz flood in 2 MB at most. At LATCHED_READER's 64, a WMS on a busy
#: machine (two CPU hogs beside the test graph) lost half of a flood's announcements before
#: its federation thread took them: lost to the reader's history, so never counted.
ROUND_READER = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1024,
                          reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.TRANSIENT_LOCAL)

#: /fed/local_weights: reliable. On a keyless topic a reader's KEEP_LAST depth is shared by
#: all writers, so it must hold every warehouse's update of a round arriving at once (with
#: depth 10, 30 warehouses lost half their updates silently: ./wms bench --only fed); 64 is
#: twice that bench's M-bar. The depth also bounds what junk can hold: Fast DDS refuses a
#: sample over ModelWeights' bound at the transport (ros_adapters/fastdds_profiles.xml,
#: silently for the node: one Fast DDS error line each), and below it at most `depth`
#: samples of 1.06 MB wait in the reader (a flood of them grew the server by 210 MB at
#: depth 256), then the node's size check refuses them.
FED_UPDATES = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=64,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
