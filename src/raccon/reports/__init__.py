"""raccon.reports."""
