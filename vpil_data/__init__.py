"""vpil: imitation learning from vague pairwise feedback.

The public Python API is :mod:`vpil_data.api` (one function per stage, returning typed
artifacts). Below it, by concern: ``stages`` (one module per pipeline stage), ``kinds``
(typed artifact kinds), ``imitation``, ``rl``, ``mpe``, ``envs``, ``feedback`` (the
annotator and Theorem 2), ``artifacts`` (the versioned store), ``formats`` (on-disk
formats), ``report`` (tables and figures) and ``nn`` (shared network pieces);
``docs/architecture.md`` draws the floors.
"""

import os as _os

__version__ = "0.1.0"

# torch's OpenMP threads sleep while they wait for work instead of spinning. Two processes that
# each train the α̂ classifier on two threads of a 2-core machine ran 3-4x slower with spinning
# threads, and an estimate alone was no faster (docs/benchmarks.md, "Threads that wait"). OpenMP
# reads this when torch is first imported, so it is set here, before any vpil module imports
# torch; a user's own OMP_WAIT_POLICY wins, and a torch imported before vpil keeps its own.
_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
