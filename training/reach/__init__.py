"""Offline reachability: dataset, V_h / Q_h learning (eqs 3-7), export and validation."""
