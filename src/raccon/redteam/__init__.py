"""``raccon redteam``: an adaptive attacker that searches for the worst attack against a
defence (:mod:`raccon.redteam.search`), over the space of :mod:`raccon.redteam.space`."""
