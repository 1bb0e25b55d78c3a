"""``raccon train`` and ``raccon model``: training and bundle inspection (registered on import)."""

from __future__ import annotations
