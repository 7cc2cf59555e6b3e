"""Load recordings and sessions into numpy arrays and DataFrames."""
