"""Gradient-based tuning of the BSMC gains (built on ``bsmc_jax``; see SPEC §7)."""
