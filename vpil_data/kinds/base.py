"""What every typed artifact kind shares: an :class:`Artifact` that knows its kind and its inputs."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, ClassVar, Generic, Mapping, TypeVar

from vpil_data.artifacts.store import Artifact, Store, fingerprint_matches, place_problem
from vpil_data.errors import InputError

K = TypeVar("K", bound="Kind")
M = TypeVar("M", bound="Metrics")


@dataclass(frozen=True)
class Metrics:
    """A kind's metrics as a frozen record: the manifest's ``metrics`` read once, by name, here.

    Subclasses declare the metrics their stage writes as fields; a field with a default is one
    that older artifacts (or some methods) lack. Whatever else the manifest records (a method's
    own summary: CAIL's confidences, SSRR's sigmoid) stays readable in :attr:`extra`.
    """

    extra: Mapping[str, Any] = dataclasses.field(default_factory=dict, kw_only=True)

    @classmethod
    def read(cls: type[M], recorded: Mapping[str, Any], where: str = "artifact") -> M:
        """The record of ``recorded`` (a manifest's metrics); a one-line error if one it needs is missing."""
        names = {f.name for f in dataclasses.fields(cls)} - {"extra"}
        required = [f.name for f in dataclasses.fields(cls) if f.default is dataclasses.MISSING
                    and f.default_factory is dataclasses.MISSING and f.name != "extra"]
        missing = [name for name in required if name not in recorded]
        if missing:
            raise InputError(f"{where} is damaged: its manifest's metrics lack {', '.join(missing)}")
        return cls(**cls._convert({k: v for k, v in recorded.items() if k in names}),
                   extra={k: v for k, v in recorded.items() if k not in names})

    @classmethod
    def _convert(cls, values: dict[str, Any]) -> dict[str, Any]:
        """Nested records from their JSON (overridden where a field is one)."""
        return values


@dataclass(frozen=True)
class TierSummary:
    """One tier's return over the episodes measured (demonstrators: its screening; pools: its episodes)."""

    return_mean: float
    return_std: float
    episodes: int | None = None
    checkpoint_step: int | None = None


@dataclass(frozen=True)
class TieredMetrics(Metrics):
    """Metrics with a ``tiers`` field, ``{tier: TierSummary}`` in the recorded order (worst first)."""

    @classmethod
    def _convert(cls, values: dict[str, Any]) -> dict[str, Any]:
        return {**values, "tiers": {tier: TierSummary(**summary) for tier, summary in values["tiers"].items()}}


@dataclass(frozen=True)
class Kind(Artifact, Generic[M]):
    """A committed artifact of one kind, with readers for that kind's files and metrics.

    Subclasses name their kind in :attr:`KIND` and the suffix their default names carry in
    :attr:`SUFFIX`; they add readers, never fields, so any :class:`Artifact` of the kind
    converts with :meth:`of`.
    """

    KIND: ClassVar[str] = ""
    SUFFIX: ClassVar[str] = ""
    METRICS: ClassVar[type] = Metrics
    """The record (a :class:`Metrics`, ``M``) that :attr:`metrics` reads the manifest's metrics into."""
    WITHHOLDABLE: ClassVar[tuple[str, ...]] = ()
    """Files a user may remove on purpose (an annotation's ground truth, to prove a learner
    never reads it): absent, they are not damage; present, they are checked like the rest."""

    @classmethod
    def of(cls: type[K], artifact: Artifact) -> K:
        """The typed view of ``artifact``; a one-line error if it is of another kind."""
        if artifact.kind != cls.KIND:
            raise InputError(f"{artifact.ref} is of kind {artifact.kind}, not {cls.KIND}")
        if isinstance(artifact, cls):
            return artifact
        return cls(artifact.kind, artifact.name, artifact.version, artifact.path, artifact.manifest)

    @classmethod
    def resolve(cls: type[K], store: Store, ref: str) -> K:
        """The artifact of this kind that ``ref`` names (newest version when none is given), with
        every file checked against its manifest: what a stage builds on is never damaged, even
        a file it does not read itself (its children would)."""
        artifact = cls.of(store.resolve(ref, cls.KIND))
        misplaced = place_problem(artifact)
        if misplaced:
            raise InputError(f"{artifact.kind} {artifact.ref} {misplaced} (vpil verify lists every problem)")
        if not fingerprint_matches(artifact.manifest):
            raise InputError(f"{artifact.kind} {artifact.ref} is damaged: its manifest's config or inputs were edited "
                             f"(vpil verify {artifact.kind}/{artifact.ref} lists every problem)")
        for relative in artifact.manifest["files"]:
            if relative in cls.WITHHOLDABLE and not (artifact.path / relative).exists():
                continue
            artifact.file(relative)
        return artifact

    @property
    def metrics(self) -> M:  # type: ignore[override]  # Artifact's is the raw dict, manifest["metrics"]
        """This artifact's metrics as its kind's frozen record (:attr:`METRICS`)."""
        return self.METRICS.read(self.manifest["metrics"], f"{self.kind} {self.ref}")

    @property
    def store(self) -> Store:
        """The store this artifact lives in (``<root>/<kind>/<name>/<version>``)."""
        return Store(self.path.parents[2])

    def input(self, kind: type[K]) -> K:
        """The input of ``kind`` this artifact was made from (the manifest's ``inputs``)."""
        for entry in self.manifest["inputs"]:
            if entry["kind"] == kind.KIND:
                return kind.resolve(self.store, entry["ref"])
        raise InputError(f"{self.kind} {self.ref} was made from no {kind.KIND}")

    def check_made_from(self, source: "Kind") -> None:
        """A one-line error unless this artifact was made from ``source`` (that name and version)."""
        made_from = self.input(type(source))
        if (made_from.name, made_from.version) != (source.name, source.version):
            raise InputError(f"{self.kind} {self.ref} was made from {source.kind} {made_from.ref}, not from {source.ref}")

    def child_name(self, suffix: str) -> str:
        """The default name of an artifact made from this one: this name, with its own kind's
        suffix replaced by ``suffix``, so names chain (``hopper`` -> ``hopper-pool`` ->
        ``hopper-annotation``) and stay unique across kinds."""
        base = self.name.removesuffix(self.SUFFIX) if self.SUFFIX else self.name
        return base + suffix
