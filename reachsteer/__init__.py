"""reachsteer: reachability-aware shared steering for a steer-by-wire test vehicle."""

__version__ = "0.1.0"
