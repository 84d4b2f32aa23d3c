"""activeid: active embodiment identification of legged robots with RL.

Layers (one direction of dependency): robots and randomization (pure data and torch), ground truth
(Pinocchio), envs (TorchRL ``EnvBase`` over :mod:`activeid.backends`), learnable modules
(:mod:`activeid.modules`), and the recipes that compose them.
"""

__version__ = "0.1.0"


def make_env(*args: object, **kwargs: object) -> "activeid.envs.LeggedEnv":  # noqa: F821
    """Build a :class:`activeid.envs.LeggedEnv` in one line (see
    :func:`activeid.factory.make_env`)."""
    from activeid.factory import make_env as _make_env

    return _make_env(*args, **kwargs)


__all__ = ["make_env", "__version__"]
