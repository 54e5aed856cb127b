"""The simulated warehouse: layout and travel (paper eqs 2-6), fleet, arrivals, the batched engine."""
