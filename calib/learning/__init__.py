"""PIRNet's learning steps: pretraining on the simulated corpus and per-magnet fine-tuning."""
