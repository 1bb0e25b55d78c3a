"""Attack specs and campaign files (paper sections V-B, V-C and Table I).

An attack is a frozen, validated spec: the taxonomy's operation x frequency x targeted impact,
a bias on the attacked payload field, a time window, and the mechanism that realises it.
The bias time ``t`` is seconds since ``start_s`` (also inside later cluster windows).
A positive bias (reporting more acceleration than true) is a collision attack, a negative one
an efficiency attack; zero-mean biases (sinusoidal, symmetric random) target stability.

Campaign files are YAML or JSON with a list ``attacks``. Unknown fields are errors that name
the field; see :func:`load_campaign`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    SerializeAsAny,
    ValidationError,
    field_validator,
    model_validator,
)

from raccon.attacks.mechanisms import MECHANISMS, MechanismParams, get_mechanism

Operation = Literal["mutation", "fabrication", "delivery_prevention"]
Frequency = Literal["discrete", "cluster", "continuous"]
Impact = Literal["collision", "efficiency", "instability"]


class CampaignError(ValueError):
    """A campaign file or attack spec is malformed; the message says where and why."""


class _Spec(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


class Bias(_Spec):
    """``constant``: +b; ``linear``: +b*t; ``sinusoidal``: +b*sin(f*t); ``random``: +U[low, high];
    ``floor``: max(true, b) (hides braking harder than b); ``scale``: b*true."""

    kind: Literal["constant", "linear", "sinusoidal", "random", "floor", "scale"]
    b: float | None = None
    f: float | None = None
    low: float | None = None
    high: float | None = None

    @model_validator(mode="after")
    def _check(self) -> Bias:
        need = {"constant": ("b",), "linear": ("b",), "sinusoidal": ("b", "f"),
                "random": ("low", "high"), "floor": ("b",), "scale": ("b",)}[self.kind]
        for name in need:
            if getattr(self, name) is None:
                raise ValueError(f"bias kind {self.kind!r} needs the parameter {name!r}")
        for name in ("b", "f", "low", "high"):
            if name not in need and getattr(self, name) is not None:
                raise ValueError(f"bias kind {self.kind!r} takes no parameter {name!r}")
        if self.kind == "random" and not self.low < self.high:  # type: ignore[operator]
            raise ValueError("random bias needs low < high")
        return self

    def mean(self) -> float:
        if self.kind == "constant":
            return float(self.b)  # type: ignore[arg-type]
        if self.kind == "linear":
            return float(self.b)  # type: ignore[arg-type]
        if self.kind == "random":
            return 0.5 * (float(self.low) + float(self.high))  # type: ignore[arg-type]
        if self.kind == "floor":
            return 1.0  # raises reported braking: a collision attack
        if self.kind == "scale":
            return 1.0 if float(self.b) < 1.0 else -1.0  # type: ignore[arg-type]
        return 0.0


class AttackSpec(_Spec):
    """One attack of a campaign."""

    name: str = Field(min_length=1, max_length=200)
    operation: Operation
    frequency: Frequency
    impact: Impact | None = None
    bias: Bias | None = None
    start_s: float = Field(0.0, ge=0)
    end_s: float | None = Field(None, gt=0)
    period_s: float | None = Field(None, gt=0)
    duration_s: float | None = Field(None, gt=0)
    field: Literal["acceleration", "speed"] = "acceleration"
    mechanism: SerializeAsAny[MechanismParams]
    description: str | None = None

    @field_validator("mechanism", mode="before")
    @classmethod
    def _mechanism(cls, value: Any) -> MechanismParams:
        if isinstance(value, MechanismParams):
            return value
        if isinstance(value, str):
            value = {"kind": value}
        if not isinstance(value, dict):
            raise ValueError("mechanism must be a name or a mapping with 'kind'")
        kind = value.get("kind")
        if not isinstance(kind, str):
            raise ValueError("mechanism needs a 'kind' (one of: "
                             + ", ".join(sorted(MECHANISMS)) + ")")
        mech = get_mechanism(kind)
        return mech.params_model.model_validate(value)

    @model_validator(mode="after")
    def _check(self) -> AttackSpec:
        mech = get_mechanism(self.mechanism.kind)
        if self.operation not in mech.operations:
            raise ValueError(
                f"mechanism {mech.name!r} cannot perform operation {self.operation!r} "
                f"(it can: {', '.join(sorted(mech.operations))})"
            )
        if self.frequency in ("cluster", "discrete") and self.period_s is None:
            raise ValueError(f"a {self.frequency} attack needs period_s")
        if self.frequency == "cluster":
            if self.duration_s is None:
                raise ValueError("a cluster attack needs duration_s")
            if self.duration_s >= self.period_s:  # type: ignore[operator]
                raise ValueError("a cluster attack needs duration_s < period_s")
        if self.frequency == "discrete" and self.duration_s is not None and (
                self.duration_s >= self.period_s):  # type: ignore[operator]
            raise ValueError("a discrete attack needs duration_s < period_s")
        if self.frequency == "continuous" and (self.period_s is not None
                                               or self.duration_s is not None):
            raise ValueError("a continuous attack takes no period_s or duration_s")
        if self.end_s is not None and self.end_s <= self.start_s:
            raise ValueError("end_s must be after start_s")
        needs_bias = mech.requires_bias(self)
        if needs_bias and self.bias is None:
            raise ValueError(f"a {self.operation} attack by {mech.name!r} needs a bias")
        if not needs_bias and self.bias is not None:
            raise ValueError(f"{mech.name!r} with operation {self.operation!r} takes no bias "
                             "(it does not change payload values)")
        return self

    @property
    def derived_impact(self) -> Impact:
        """The targeted impact: given, or derived from the sign of the bias."""
        if self.impact is not None:
            return self.impact
        if self.bias is None:
            return "instability"
        m = self.bias.mean()
        if self.bias.kind in ("constant", "linear", "random", "floor", "scale") and abs(m) > 1e-12:
            return "collision" if m > 0 else "efficiency"
        return "instability"


class Campaign(_Spec):
    """A named list of attacks."""

    attacks: list[AttackSpec] = Field(min_length=1)
    description: str | None = None

    @model_validator(mode="after")
    def _unique(self) -> Campaign:
        seen: set[str] = set()
        for a in self.attacks:
            if a.name in seen:
                raise ValueError(f"attack name {a.name!r} appears twice")
            if a.name == "benign":
                raise ValueError("'benign' is reserved for the run without attack")
            seen.add(a.name)
        return self


def _format_error(err: ValidationError, source: str) -> str:
    lines = [f"invalid campaign {source}:"]
    for e in err.errors():
        loc = ""
        for part in e["loc"]:
            loc += f"[{part}]" if isinstance(part, int) else (f".{part}" if loc else str(part))
        msg = e["msg"]
        if e["type"] == "extra_forbidden":
            msg = f"unknown field {e['loc'][-1]!r}"
        elif msg.startswith("Value error, "):
            msg = msg[len("Value error, "):]
        lines.append(f"  {loc or '(top level)'}: {msg}")
    return "\n".join(lines)


def parse_campaign(data: Any, source: str = "<data>") -> Campaign:
    """Validate already-parsed campaign data (a mapping with ``attacks``)."""
    if not isinstance(data, dict):
        raise CampaignError(f"invalid campaign {source}: the top level must be a mapping with "
                            "a list 'attacks'")
    try:
        return Campaign.model_validate(data)
    except ValidationError as err:
        raise CampaignError(_format_error(err, source)) from None


def load_campaign(path: str | Path) -> Campaign:
    """Load a campaign from a ``.yaml``/``.yml`` or ``.json`` file."""
    p = Path(path)
    if not p.is_file():
        raise CampaignError(f"campaign file not found: {p}")
    try:
        text = p.read_text(encoding="utf-8", errors="strict")
    except UnicodeDecodeError as err:
        raise CampaignError(f"campaign file {p} is not UTF-8 text: {err}") from None
    try:
        if p.suffix.lower() in (".yaml", ".yml"):
            data = yaml.safe_load(text)
        elif p.suffix.lower() == ".json":
            data = json.loads(text)
        else:
            raise CampaignError(f"campaign file {p} must end in .yaml, .yml or .json")
    except (yaml.YAMLError, json.JSONDecodeError) as err:
        raise CampaignError(f"campaign file {p} is not valid {p.suffix[1:].upper()}: {err}"
                            ) from None
    return parse_campaign(data, str(p))


def builtin_campaign(name: str) -> Campaign:
    """A campaign shipped with the package (``raccon/suites/NAME.yaml``)."""
    from importlib import resources

    files = resources.files("raccon") / "suites"
    candidate = files / f"{name}.yaml"
    if not candidate.is_file():
        names = sorted(p.name[:-5] for p in files.iterdir() if p.name.endswith(".yaml"))
        raise CampaignError(f"no built-in campaign {name!r}; available: {', '.join(names)}")
    return parse_campaign(yaml.safe_load(candidate.read_text()), f"builtin:{name}")
