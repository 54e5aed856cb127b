# The federated server announces round `round` (paper Alg. 2), signed like a global model.
#
# Every field is bounded (as in ModelWeights.msg; a stamp instead of the unbounded Header),
# so a reader whose history is PREALLOCATED (ros_adapters/fastdds_profiles.xml) refuses a
# larger sample at the transport: a WMS's reader holds 64 of them (ros_adapters/qos.py).

builtin_interfaces/Time stamp      # when it was announced (wall clock)
uint32 round                       # from 0
uint16[<=1024] selected            # warehouse ids chosen for this round (M-bar of M, <= 1024)
builtin_interfaces/Time deadline   # updates later than this are dropped (wall-clock time)
uint32 local_epochs                # Omega: local PPO epochs before sending
string<=32 aggregation             # "mean" (eq 18), "sample_weighted", "median", "trimmed_mean"
string<=64 digest                  # sha256 hex over every field but the stamp (fed_server.rounds)
string<=64 key_id                  # the server's public key id; empty when unsigned
uint8[<=64] signature              # Ed25519 signature over the digest; empty when unsigned
