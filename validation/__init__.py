"""Independent reference models for validating the simulated robot (numpy and SciPy only)."""
