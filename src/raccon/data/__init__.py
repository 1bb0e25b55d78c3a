"""raccon.data."""
