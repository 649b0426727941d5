"""Bench device drivers and adapters (trackers, sensor arrays, robots)."""
