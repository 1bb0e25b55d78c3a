"""raccon.onboard: the on-board runtime (Predictor, Comparator, Mitigator, Data Collector)."""
