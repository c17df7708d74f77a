"""Tasks: the real systems (simulated or physical) policies are learned for."""
