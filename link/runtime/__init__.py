"""The runtime both nodes stand on: node skeleton, executive, rings, real-time set-up, faults."""
