"""The servo bus: transport, typed requests, the sans-IO exchange, the line, the backends."""
