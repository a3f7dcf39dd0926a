"""vpil: imitation learning from vague pairwise feedback.

The public Python API is :mod:`vpil_data.api` (one function per stage, returning typed
artifacts). Below it, by concern: ``stages`` (one module per pipeline stage), ``kinds``
(typed artifact kinds), ``imitation``, ``rl``, ``mpe``, ``envs``, ``feedback`` (the
annotator and Theorem 2), ``artifacts`` (the versioned store), ``formats`` (on-disk
formats), ``report`` (tables and figures) and ``nn`` (shared network pieces);
``docs/architecture.md`` draws the floors.
"""

__version__ = "0.1.0"
