"""Gradient-based tuning of the BSMC gains (built on ``bsmc_jax``; see docs/model_and_law.md §8)."""
