"""The plant simulator node: the truth model, actuators, sensors and faults."""
