"""The flight software node: the control law, its observers and filters, the rate groups."""
