"""Offline simulation: vehicle dynamics (paper eqs 21-30), driver model, scenarios, episodes."""
