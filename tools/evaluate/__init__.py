"""`reachsteer evaluate`: the real controller loop against the simulated car over many cases,
driver alone vs shared control on common random numbers (docs/shared_control.md)."""
