"""MODEST algorithms: each step as a readable NumPy reference and a numba fast path."""
