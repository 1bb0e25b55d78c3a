"""raccon.attacks."""
