"""The system: the two nodes composed, as a flight launcher (processes, bus, recorder,
telemetry) and as the compiled closed loop of the offline runs. Product, not tooling."""
