"""Grain breakage: screening, the PD batch, fragment replacement, the geometry worker pool, strength calibration."""
