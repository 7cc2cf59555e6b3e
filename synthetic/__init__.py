"""Synthetic signals, synthetic recordings and simulated worlds, below the models and the replay."""
