"""Typed artifact kinds: each owns its files, readers and metrics, and knows its inputs.

Each kind reads its manifest's metrics into a frozen record (``Policy.metrics.final_return_mean``,
:class:`PolicyMetrics`), so no code outside this package reads a metric by its string key.
Stages read their inputs through these classes and write the files they name; they never
import one another. ``Pool.resolve(store, "hopper-pool")`` is a :class:`Pool`; any
:class:`~vpil_data.artifacts.store.Artifact` of the kind converts with ``Pool.of(artifact)``.
"""

from vpil_data.artifacts.store import Artifact
from vpil_data.kinds.alpha_estimate import AlphaEstimate, AlphaEstimateMetrics
from vpil_data.kinds.annotation import Annotation, AnnotationMetrics, Gamma
from vpil_data.kinds.base import Kind, Metrics, TierSummary
from vpil_data.kinds.demonstrators import EXPERT, Demonstrators, DemonstratorsMetrics
from vpil_data.kinds.occupancy import Occupancy, OccupancyMetrics
from vpil_data.kinds.policy import Policy, PolicyMetrics, Reference
from vpil_data.kinds.pool import Pool, PoolMetrics, Transitions

CLASSES: dict[str, type[Kind]] = {k.KIND: k for k in (Demonstrators, Pool, Annotation, Occupancy, AlphaEstimate, Policy)}


def typed(artifact: Artifact) -> Kind:
    """The typed view of any artifact, by its kind."""
    return CLASSES[artifact.kind].of(artifact)


__all__ = ["AlphaEstimate", "AlphaEstimateMetrics", "Annotation", "AnnotationMetrics", "CLASSES", "Demonstrators",
           "DemonstratorsMetrics", "EXPERT", "Gamma", "Kind", "Metrics", "Occupancy", "OccupancyMetrics", "Policy",
           "PolicyMetrics", "Pool", "PoolMetrics", "Reference", "TierSummary", "Transitions", "typed"]
