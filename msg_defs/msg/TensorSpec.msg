# Name and shape of one tensor inside ModelWeights.data (row-major, float32).

string name
uint32[] shape
