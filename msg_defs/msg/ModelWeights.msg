# Serialized policy and value weights: a warehouse's local update or the server's global model.
#
# Every field is bounded, so the type has a maximum serialized size (about 1.1 MB) and a
# reader whose history is PREALLOCATED (config/fastdds_profiles.xml: the readers of
# /fed/local_weights and /fed/global_weights) refuses a larger sample in Fast DDS, from
# its first fragment, before any of it is stored. The bounds, with their margin over the
# largest model the project builds (the presets: 3 to 14 robots):
# - data: 262144 floats (1 MiB). Largest: the per_robot network, 121732 floats for any
#   fleet; mlp with the rich observation 95403 at 14 robots. Fits mlp up to about 300
#   robots (paper observation) or 100 (rich); ros_adapters.convert_fed.check_fits refuses
#   a bigger model when the node starts.
# - architecture_id 1024 chars (mlp lists one action width per robot: 637 at 300 robots);
#   16 tensors of 2 dimensions, names up to 20 chars; sha256 hex digest 64 chars, key id
#   16, Ed25519 signature 64 bytes.

builtin_interfaces/Time stamp  # when it was sent (wall clock)
string<=64 sender              # "warehouse_<m>" or "fed_server"
uint32 round                   # federation round these weights belong to
uint64 sample_count            # transitions behind the update (for sample-weighted averaging)
string<=1024 architecture_id   # e.g. "ppo-mlp-v1:obs=16:nvec=3,...:h=128x128x128"; must match
TensorSpec[<=64] tensors       # in order; their sizes add up to len(data)
float32[<=262144] data         # all tensors, flattened and concatenated
string<=64 digest              # sha256 hex over sender, round, sample_count, architecture_id, tensors, data
string<=64 key_id              # signer's public key id; empty when unsigned
uint8[<=64] signature          # Ed25519 signature over the digest; empty when unsigned
