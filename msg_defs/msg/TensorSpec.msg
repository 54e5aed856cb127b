# Name and shape of one tensor inside ModelWeights.data (row-major, float32). Bounded, so
# that ModelWeights is (see there).

string<=128 name
uint32[<=8] shape
