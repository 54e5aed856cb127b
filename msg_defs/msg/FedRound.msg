# The federated server announces round `round` (paper Alg. 2).

std_msgs/Header header
uint32 round                    # from 0
uint16[] selected               # warehouse ids chosen for this round (M-bar of M)
builtin_interfaces/Time deadline   # updates later than this are dropped (wall-clock time)
uint32 local_epochs             # Omega: local PPO epochs before sending
string aggregation              # "mean" (eq 18), "sample_weighted", "median", "trimmed_mean"
