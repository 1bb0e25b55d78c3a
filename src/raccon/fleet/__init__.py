"""raccon.fleet: the fleet service (signed model metadata, publishing, the update server)."""
