"""Reachability-aware reinforcement learning of the machine action (paper section IV.C-D)."""
