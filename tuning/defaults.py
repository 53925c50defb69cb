"""The tuner's names and default settings, importable without JAX (``bsmc tune --help``
builds its options from them; :class:`tuning.tuner.TuneConfig` takes its defaults from here)."""

from __future__ import annotations

import types

GRAD_MODES = ("rev", "fwd")
METHODS = ("gradient", "lbfgs", "cmaes", "hybrid")
SCHEDULES = ("constant", "cosine", "exponential")
#: optax optimizers accepted by name (each takes ``learning_rate``).
OPTIMIZERS = (
    "adam", "adamw", "nadam", "radam", "adabelief", "amsgrad",
    "lion", "lamb", "rmsprop", "sgd", "adagrad", "yogi",
)  # fmt: skip
GAIN_NAMES = tuple(f"eta{i}" for i in range(1, 5)) + tuple(f"gamma{i}" for i in range(1, 5))
BOUNDS_LOW = (0.1,) * 4 + (1e-4,) * 4
BOUNDS_HIGH = (25.0,) * 4 + (0.5,) * 4

#: ``bsmc tune``'s default number of knots (the library's ``TuneConfig`` defaults to 1,
#: constant gains), and the learning rate and roughness weight it uses for a schedule.
CLI_KNOTS = 16
#: ``bsmc tune``'s default method: the best at the default settings in
#: ``experiments/bench_tuners.py`` (docs/tuning.md); without the ``cmaes`` package it falls
#: back to the gradient method, and says so.
CLI_METHOD = "hybrid"
CLI_FALLBACK_METHOD = "gradient"
SCHEDULED_LR = 0.1
SCHEDULED_SMOOTH = 3.0

#: Defaults of ``bsmc tune`` (and of ``TuneConfig``), read as attributes.
TUNE = types.SimpleNamespace(
    n_train=32,
    n_val=128,
    seed=0,
    T=12.0,
    dt=2e-3,
    mode="sampled",
    steps=60,
    lr=0.03,
    optimizer="adam",
    schedule="cosine",
    clip=1.0,
    grad="rev",
    restarts=1,
    val_every=5,
    patience=0,
    revert=0,
    method="gradient",
    knots=1,
    smooth=0.0,
    hybrid_split=1.0 / 3.0,
    hybrid_knots=1,
    resample=False,
    budget=None,
    sigma0=0.5,
    hard_keep=0,
    warm_T=None,
)
