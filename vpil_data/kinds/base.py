"""What every typed artifact kind shares: an :class:`Artifact` that knows its kind and its inputs."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, TypeVar

from vpil_data.artifacts.store import Artifact, Store, fingerprint_matches
from vpil_data.errors import InputError

K = TypeVar("K", bound="Kind")


@dataclass(frozen=True)
class Kind(Artifact):
    """A committed artifact of one kind, with readers for that kind's files and metrics.

    Subclasses name their kind in :attr:`KIND` and the suffix their default names carry in
    :attr:`SUFFIX`; they add readers, never fields, so any :class:`Artifact` of the kind
    converts with :meth:`of`.
    """

    KIND: ClassVar[str] = ""
    SUFFIX: ClassVar[str] = ""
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
        if not fingerprint_matches(artifact.manifest):
            raise InputError(f"{artifact.kind} {artifact.ref} is damaged: its manifest's config or inputs were edited "
                             f"(vpil verify {artifact.kind}/{artifact.ref} lists every problem)")
        for relative in artifact.manifest["files"]:
            if relative in cls.WITHHOLDABLE and not (artifact.path / relative).exists():
                continue
            artifact.file(relative)
        return artifact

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

    def child_name(self, suffix: str) -> str:
        """The default name of an artifact made from this one: this name, with its own kind's
        suffix replaced by ``suffix``, so names chain (``hopper`` -> ``hopper-pool`` ->
        ``hopper-annotation``) and stay unique across kinds."""
        base = self.name.removesuffix(self.SUFFIX) if self.SUFFIX else self.name
        return base + suffix
