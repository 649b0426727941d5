"""Declarative files under ``procedures/``: bench configs and collection plans, validated on load."""
