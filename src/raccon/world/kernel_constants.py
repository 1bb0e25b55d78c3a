"""Constants the world's numba kernels share, and the map of those kernels by job.

The closed-loop world is compiled from these modules, each working on the batch arrays named
in :mod:`raccon.world.layout` (one row per scenario):

- :mod:`raccon.world.rng`: the counter-based random streams and their stream ids;
- :mod:`raccon.world.attack_kernels`: the attacker's windows, triggers and forged values;
- :mod:`raccon.world.channel`: the V2V channel (sending, injection, latency, queueing,
  delivery through the receiver's checks, the ego's message log);
- :mod:`raccon.world.engine`: the stepping engine (:func:`~raccon.world.engine.advance`),
  the ACM, the online metrics and the trace recorder;
- :mod:`raccon.world.borrow`: array views the kernels hold without numba's reference
  counting (the engine and the on-board step borrow their arguments on entry).

They call each other's kernels, most of them inlined (``inline="always"``), while numba's
cache only checks the file that defines a cached function; the cache directory that
:func:`raccon._numba_cache_dir` keys on a hash of every source file is what makes this split
safe: an edit to any of them gives every caller a fresh cache.
"""

from __future__ import annotations

from raccon.world.environments import GRAVITY_MPS2

#: fast-math flags without ``nnan``/``ninf``: the receiver's finiteness checks must survive
FASTMATH = {"contract", "arcp", "afn", "nsz", "reassoc"}
GRAVITY = GRAVITY_MPS2
#: kg/m^3 at sea level and 15 C (the leader model's drag uses it too)
AIR_DENSITY = 1.225
#: below this speed the time headway is undefined (metrics, the attacker's THW trigger)
MIN_SPEED_FOR_THW_MPS = 1.0
