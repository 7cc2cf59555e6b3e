"""Device simulators that speak the real wire protocols, synthetic signals, and session replay."""
