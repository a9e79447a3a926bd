"""Virtual-CAN vehicle simulator (`reachsteer sim`), in-process rig and the pieces behind them; see docs/vsim.md.

Modules: config (SimConfig), ecus (frames from the DBC), actuator (steer-by-wire), faults (injection, flood),
sim (VehicleSimulator), rig (InProcessRig with the real Controller), trace, summary, cli.
"""
