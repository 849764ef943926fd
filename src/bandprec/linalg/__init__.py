"""The linear algebra of the preconditioner: band assembly and band Cholesky (eqs. 12-15), trust-region steps."""

from __future__ import annotations

from bandprec.linalg.band import NotPositiveDefiniteError
from bandprec.linalg.trust_region import TrustRegion

__all__ = ["NotPositiveDefiniteError", "TrustRegion"]
