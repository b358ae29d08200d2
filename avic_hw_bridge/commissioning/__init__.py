"""Bring-up on real drives before anything moves: `avic hw check` and `avic hw calibrate`."""
