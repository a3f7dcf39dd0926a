"""The artifact store: immutable, versioned, hashed folders with a manifest each."""

from vpil_data.artifacts.store import Artifact, Draft, Store, parse_ref

__all__ = ["Artifact", "Draft", "Store", "parse_ref"]
