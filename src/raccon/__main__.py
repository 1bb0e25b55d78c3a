"""``python -m raccon``: the command line."""

from raccon.cli import run

run()
