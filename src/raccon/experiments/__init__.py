"""raccon.experiments: every experiment of the paper, each a library function."""
