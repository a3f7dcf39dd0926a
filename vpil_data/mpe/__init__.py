"""Mixture-proportion estimators (pure functions of two score arrays) and the Γ± classifier."""

from vpil_data.mpe.estimators import MPEResult, bbe, elkan_noto
from vpil_data.mpe.km import km, km1, km2

ESTIMATORS = {"bbe": bbe, "km1": km1, "km2": km2, "en": elkan_noto}

__all__ = ["ESTIMATORS", "MPEResult", "bbe", "elkan_noto", "km", "km1", "km2"]
