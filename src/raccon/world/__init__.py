"""raccon.world."""
