"""The model data both nodes read: the vehicle file, the aerodynamic tables, the scenarios."""
