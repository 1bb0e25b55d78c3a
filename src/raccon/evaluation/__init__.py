"""raccon.evaluation: campaigns, scoring and experiments."""
