"""Controllers: the BSMC law, its gains, and the LQR and SMC baselines."""
