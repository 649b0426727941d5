"""The physical (or simulated) bench: opening its devices, checking them, and the burst loop."""
