"""The simulated bench: the plant and its effects, plant-only runs, and the effects study."""
