"""Analyses of flights: the reproduction of the paper and its claims, campaigns, bounds, margins, trim."""
