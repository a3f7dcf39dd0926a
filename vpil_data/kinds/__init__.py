"""Typed artifact kinds: each owns its files, readers and metrics, and knows its inputs.

Stages read their inputs through these classes and write the files they name; they never
import one another. ``Pool.resolve(store, "hopper-pool")`` is a :class:`Pool`; any
:class:`~vpil_data.artifacts.store.Artifact` of the kind converts with ``Pool.of(artifact)``.
"""

from vpil_data.artifacts.store import Artifact
from vpil_data.kinds.alpha_estimate import AlphaEstimate
from vpil_data.kinds.annotation import Annotation, Gamma
from vpil_data.kinds.base import Kind
from vpil_data.kinds.demonstrators import EXPERT, Demonstrators
from vpil_data.kinds.occupancy import Occupancy
from vpil_data.kinds.policy import Policy, Reference
from vpil_data.kinds.pool import Pool, Transitions

CLASSES: dict[str, type[Kind]] = {k.KIND: k for k in (Demonstrators, Pool, Annotation, Occupancy, AlphaEstimate, Policy)}


def typed(artifact: Artifact) -> Kind:
    """The typed view of any artifact, by its kind."""
    return CLASSES[artifact.kind].of(artifact)


__all__ = ["AlphaEstimate", "Annotation", "CLASSES", "Demonstrators", "EXPERT", "Gamma", "Kind", "Occupancy",
           "Policy", "Pool", "Reference", "Transitions", "typed"]
