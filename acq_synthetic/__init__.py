"""Synthetic signals, synthetic recordings and simulated worlds, below the models and the replay.

Simulators, benchmarks, tests and the demo take their data from here; nothing
here imports the clients, the coordinator, the models or the replay.
"""
