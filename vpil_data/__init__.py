"""vpil: imitation learning from vague pairwise feedback.

All logic lives in this package, by concern: ``artifacts`` (the versioned store),
``formats`` (on-disk formats), ``envs``, ``rl`` (PPO and rollouts), ``stages`` (one module
per pipeline stage) and ``report`` (tables).
"""

__version__ = "0.1.0"
