"""Simulation: scenarios, the sampler, the closed loop and batches."""
