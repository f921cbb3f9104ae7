"""scikit-learn's estimator protocol (``get_params`` / ``set_params``, nested ``a__b`` names,
a ``repr`` of the parameters) without depending on scikit-learn: ``sklearn.base.clone``,
``GridSearchCV`` and ``Pipeline`` work on koopfast's estimators and dictionaries when it is
installed, and nothing needs it otherwise."""

from __future__ import annotations

import copy
import inspect


class Params:
    """Parameters are the named arguments of ``__init__``, stored unchanged as attributes."""

    @classmethod
    def _param_names(cls) -> list[str]:
        sig = inspect.signature(cls.__init__)
        return [
            p.name
            for p in sig.parameters.values()
            if p.name != "self" and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)
        ]

    def get_params(self, deep: bool = True) -> dict:
        """The parameters; with ``deep``, also those of nested estimators as ``name__param``."""
        out = {}
        for name in self._param_names():
            value = getattr(self, name)
            out[name] = value
            if deep and hasattr(value, "get_params") and not isinstance(value, type):
                for k, v in value.get_params(deep=True).items():
                    out[f"{name}__{k}"] = v
        return out

    def set_params(self, **params):
        """Sets parameters (``name__param`` reaches into a nested estimator); returns self."""
        names = self._param_names()
        nested: dict[str, dict] = {}
        for key, value in params.items():
            name, _, sub = key.partition("__")
            if name not in names:
                raise ValueError(
                    f"invalid parameter {name!r} for {type(self).__name__}; "
                    f"valid parameters: {', '.join(names)}"
                )
            if sub:
                nested.setdefault(name, {})[sub] = value
            else:
                setattr(self, name, value)
        defaults = inspect.signature(type(self).__init__).parameters
        for name, sub in nested.items():
            target = getattr(self, name)
            default = defaults[name].default
            if target is default and hasattr(default, "set_params"):
                # The signature's default object is shared by every instance: set a copy.
                target = copy.deepcopy(default)
                setattr(self, name, target)
            if target is None or not hasattr(target, "set_params"):
                raise ValueError(
                    f"cannot set {name}__{next(iter(sub))}: {name} is {target!r}, which has no "
                    "parameters; set it to an estimator first"
                )
            target.set_params(**sub)
        return self

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.get_params(deep=False).items())
        return f"{type(self).__name__}({args})"
