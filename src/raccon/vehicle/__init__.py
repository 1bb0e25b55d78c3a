"""raccon.vehicle: the vehicle side of the fleet (pulling and installing signed model updates)."""
