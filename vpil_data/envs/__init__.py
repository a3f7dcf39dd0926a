"""Environments: specs that serialise into manifests, and how to make them."""

from vpil_data.envs.spec import EnvSpec, environment_versions

__all__ = ["EnvSpec", "environment_versions"]
