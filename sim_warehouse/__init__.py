"""The simulated warehouse: layout and travel (eqs 2-6), fleet, arrivals, the batched engine."""
