"""lpvcert: offline certification of quasi-LPV MPC, and a runtime that runs only what is certified."""
__version__ = "0.1.0"
