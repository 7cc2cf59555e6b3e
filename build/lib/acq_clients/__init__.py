"""Acquisition clients: the per-device runtime that records runs, and the device drivers."""
