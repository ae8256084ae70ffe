"""Stimulus Studio: make and run face stimuli with person-specific Active Appearance Models."""

__version__ = "0.1.0"
