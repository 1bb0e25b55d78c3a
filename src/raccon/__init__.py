"""raccon: resilient CACC against V2V attacks."""

__version__ = "0.1.0"
