"""Federation: round protocol, FedAvg (eq 18), update validation."""
