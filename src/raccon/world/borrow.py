"""Arrays a kernel borrows: views numba does not reference-count.

numba counts references to every array a compiled function holds, and it keeps counting
when a helper is inlined (``inline="always"``): each array argument of each inlined call is
incremented on the way in and decremented on the way out, with atomic instructions, wherever
its pruning pass cannot pair them up (a helper with branches and calls). In the world's step
those pairs were more than half of the time (``perf``: 58 % of the compiled code's samples
in ``NRT_incref``/``NRT_decref``), more than the physics.

:func:`borrow` gives a kernel a view of an array without the array's ``meminfo`` (the
reference count) and parent: the same data, shape and strides, which numba's runtime does
not count (``NRT_incref`` of a null meminfo does nothing, and the compiler drops it). A
kernel borrows its arguments once on entry, and only its arguments (or views of them): the
caller's arrays are what keep the data alive. An array made inside the kernel must not be
borrowed (numba frees it after its last use, which is the borrow), nor may a borrowed view
be returned or kept beyond the call. It changes no result: the same runs, bit for bit
(metrics, traces, message logs and strings of every built-in law).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, cast

import numpy as np
from numba.core import cgutils, types
from numba.extending import intrinsic


def _borrow(typingctx: Any, arr: types.Array) -> Any:
    if not isinstance(arr, types.Array):
        return None

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        src = context.make_array(arr)(context, builder, value=args[0])
        out = context.make_array(arr)(context, builder)
        for name in ("nitems", "itemsize", "data", "shape", "strides"):
            setattr(out, name, getattr(src, name))
        out.meminfo = cgutils.get_null_value(out.meminfo.type)
        out.parent = cgutils.get_null_value(out.parent.type)
        return out._getvalue()

    return arr(arr), codegen


#: a view of an array that numba does not reference-count (see the module; compiled code only)
borrow = cast(Callable[[np.ndarray], np.ndarray], intrinsic(_borrow))
