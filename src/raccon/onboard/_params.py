"""The scikit-learn parameter convention for the on-board components."""

from __future__ import annotations

import inspect
from typing import Any


class Params:
    """``get_params``/``set_params`` from the ``__init__`` signature, as scikit-learn's
    estimators have them, so tools that clone or grid-search estimators
    (``sklearn.base.clone``) take RACCON's components too. ``__init__`` must store each
    keyword argument under its own name and do nothing else."""

    @classmethod
    def _param_names(cls) -> list[str]:
        sig = inspect.signature(cls.__init__)
        return [p.name for p in sig.parameters.values() if p.name != "self"
                and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)]

    def get_params(self, deep: bool = True) -> dict[str, Any]:
        return {name: getattr(self, name) for name in self._param_names()}

    def set_params(self, **params: Any) -> Params:
        names = self._param_names()
        for key, value in params.items():
            if key not in names:
                raise ValueError(f"{type(self).__name__} has no parameter {key!r}; its "
                                 f"parameters: {', '.join(names)}")
            setattr(self, key, value)
        return self
