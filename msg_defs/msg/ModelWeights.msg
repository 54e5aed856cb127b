# Serialized policy and value weights: a warehouse's local update or the server's global model.

std_msgs/Header header
string sender              # "warehouse_<m>" or "fed_server"
uint32 round               # federation round these weights belong to
uint64 sample_count        # transitions behind the update (for sample-weighted averaging)
string architecture_id     # e.g. "ppo-mlp-v1:obs=26:robots=10"; must match to be averaged
TensorSpec[] tensors       # in order; their sizes add up to len(data)
float32[] data             # all tensors, flattened and concatenated
string digest              # sha256 hex over sender, round, sample_count, architecture_id, tensors, data
string key_id              # signer's public key id; empty when unsigned
uint8[] signature          # Ed25519 signature over the digest; empty when unsigned
