"""raccon.metrics."""
