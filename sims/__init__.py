"""Scenarios and experiments built on the jointlimit library."""
