"""Driving models evaluated by mdnex: the bundled baselines and the reference model.

Every model is a plugin (see :mod:`mdnex.plugin`); ``mdnex models`` lists the installed ones.
"""

from mdnex.plugin import installed_models, load_model

__all__ = ["installed_models", "load_model"]
