"""The simulated bench: the plant and its effects, the table between them and the diagnosis'
catalog, plant-only runs, and the effects study."""
