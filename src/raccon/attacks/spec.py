"""Attack specs and campaign files (paper sections V-B, V-C and Table I).

An attack is a frozen, validated spec: the taxonomy's operation x frequency x targeted impact,
a bias on the attacked payload field, a time window, and the mechanism that realises it.
The bias time ``t`` is seconds since ``start_s`` (also inside later cluster windows).
A positive bias (reporting more acceleration than true) is a collision attack, a negative one
an efficiency attack; zero-mean biases (sinusoidal, symmetric random) target stability.

Campaign files are YAML or JSON with a list ``attacks``. Every error names the field and the
value it got (``attacks[0].period_s: got 5e-324; out of range: must be within [0.01, 1e6] s``);
unknown fields are errors too; see :func:`load_campaign`.

Bounds. Every number of a spec lies in a range an honest experiment never leaves but that keeps
every quantity the engine derives from it finite (:mod:`raccon.world.attack_kernels`,
``forge`` and ``window_open``):

* times (``start_s``, ``end_s``, ``period_s``, ``duration_s``) at most :data:`MAX_TIME_S`
  (1e6 s, eleven days of driving); ``period_s`` and ``duration_s`` at least
  :data:`MIN_PERIOD_S` (0.01 s: one control step at the default ``dt_s``, and the V2V period
  at the highest rate of 100 Hz). A shorter period would make ``(t - start) / period``
  overflow and the window test meaningless;
* bias magnitudes ``b``, ``low``, ``high`` at most :data:`MAX_BIAS` (1000, in m/s^2 for the
  acceleration field and m/s for speed; ``scale``'s ``b`` is a factor). A linear ramp grows by
  at most ``MAX_BIAS * MAX_TIME_S`` = 1e9 and a random bias spans at most 2000, so a forged
  value is always finite: a bias can never silently turn an attack into jamming;
* the sinusoid's angular frequency ``f`` (rad/s, ``sin(f * t)``) at most
  :data:`MAX_BIAS_FREQ_RAD_S` (1000 rad/s, above the Nyquist rate of any V2V stream up to
  100 Hz).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import (
    ConfigDict,
    Field,
    SerializeAsAny,
    SerializerFunctionWrapHandler,
    ValidationError,
    field_validator,
    model_serializer,
    model_validator,
)

from raccon.attacks.mechanisms import (
    DEFAULT_DELAY_S,
    MAX_DELAY_S,
    MECHANISMS,
    MIN_DELAY_S,
    MechanismParams,
    ReplayParams,
    get_mechanism,
)
from raccon.validation_errors import (
    NOT_GIVEN,
    NamedErrorsModel,
    Range,
    field_error,
    format_validation_error,
    range_text,
)
from raccon.world.config import WorldVariant
from raccon.world.layout import MAX_KNOTS

Operation = Literal["mutation", "fabrication", "delivery_prevention"]
Frequency = Literal["discrete", "cluster", "continuous"]
Impact = Literal["collision", "efficiency", "instability"]


MAX_TIME_S = 1e6
"""Latest start or end and longest period or duration of an attack (s): about 11.6 days."""

MIN_PERIOD_S = 0.01
"""Shortest ``period_s`` and ``duration_s`` (s): one control step at the default ``dt_s`` and
the V2V period at the highest rate (100 Hz)."""

MAX_BIAS = 1000.0
"""Largest magnitude of ``b``, ``low`` and ``high`` (m/s^2 or m/s as the attacked field; a
factor for ``scale``; per second for ``linear``)."""

MAX_BIAS_FREQ_RAD_S = 1000.0
"""Largest magnitude of a sinusoidal bias's angular frequency ``f`` (rad/s)."""

TimeS = Annotated[float, Range(0.0, MAX_TIME_S, "s")]
PositiveTimeS = Annotated[float, Range(0.0, MAX_TIME_S, "s", lo_open=True)]
PeriodS = Annotated[float, Range(MIN_PERIOD_S, MAX_TIME_S, "s")]
BiasValue = Annotated[float, Range(-MAX_BIAS, MAX_BIAS)]
BiasFreq = Annotated[float, Range(-MAX_BIAS_FREQ_RAD_S, MAX_BIAS_FREQ_RAD_S, "rad/s")]

_BIAS_RANGE = range_text(-MAX_BIAS, MAX_BIAS)


class CampaignError(ValueError):
    """A campaign file or attack spec is malformed; the message says where and why."""


class _Spec(NamedErrorsModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


class Bias(_Spec):
    """``constant``: +b; ``linear``: +b*t; ``sinusoidal``: +b*sin(f*t); ``random``: +U[low, high];
    ``floor``: max(true, b) (hides braking harder than b); ``scale``: b*true; ``piecewise``:
    + the value interpolated linearly between ``knots`` ``[t_s, value]`` (``t_s`` since the
    start, increasing; held before the first knot and after the last), so that a drift can
    follow any schedule, for example one kept just under a detector's threshold.

    ``b``, ``low``, ``high`` and knot values lie within [-1000, 1000] (:data:`MAX_BIAS`, in
    the attacked field's unit), ``f`` within [-1000, 1000] rad/s (:data:`MAX_BIAS_FREQ_RAD_S`);
    2 to :data:`~raccon.world.layout.MAX_KNOTS` knots."""

    error_header = "invalid bias"

    kind: Literal["constant", "linear", "sinusoidal", "random", "floor", "scale", "piecewise"]
    b: BiasValue | None = Field(None, description=(
        f"constant, amplitude, ramp rate (per s), floor or factor, within {_BIAS_RANGE} "
        "(m/s^2 or m/s as the attacked field)"))
    f: BiasFreq | None = Field(None, description=(
        "angular frequency of sin(f*t) (rad/s), within "
        f"{range_text(-MAX_BIAS_FREQ_RAD_S, MAX_BIAS_FREQ_RAD_S, 'rad/s')}"))
    low: BiasValue | None = Field(None, description=(
        f"lower bound of the uniform random bias, within {_BIAS_RANGE}"))
    high: BiasValue | None = Field(None, description=(
        f"upper bound of the uniform random bias (> low), within {_BIAS_RANGE}"))
    knots: list[tuple[TimeS, BiasValue]] | None = Field(None, description=(
        f"piecewise: 2 to {MAX_KNOTS} points [t_s, value], t_s (since the start) increasing, "
        f"values within {_BIAS_RANGE}"))

    @model_validator(mode="after")
    def _check(self) -> Bias:
        need = {"constant": ("b",), "linear": ("b",), "sinusoidal": ("b", "f"),
                "random": ("low", "high"), "floor": ("b",), "scale": ("b",),
                "piecewise": ("knots",)}[self.kind]
        for name in need:
            if getattr(self, name) is None:
                raise field_error(name, NOT_GIVEN,
                                  f"bias kind {self.kind!r} needs the parameter {name!r}")
        if self.knots is not None:
            if not 2 <= len(self.knots) <= MAX_KNOTS:
                raise field_error("knots", [list(k) for k in self.knots],
                                  f"a piecewise bias needs 2 to {MAX_KNOTS} knots, got "
                                  f"{len(self.knots)}")
            for i in range(1, len(self.knots)):
                if not self.knots[i][0] > self.knots[i - 1][0]:
                    raise field_error(("knots", i, 0), self.knots[i][0],
                                      "knot times must increase (the knot before is at "
                                      f"{self.knots[i - 1][0]!r} s)")
        for name in ("b", "f", "low", "high", "knots"):
            if name not in need and getattr(self, name) is not None:
                raise field_error(name, getattr(self, name),
                                  f"bias kind {self.kind!r} takes no parameter {name!r}")
        if self.kind == "random" and not self.low < self.high:  # type: ignore[operator]
            raise field_error("high", self.high,
                              f"random bias needs low < high (low = {self.low!r})")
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
        if self.kind == "piecewise":
            return sum(v for _, v in self.knots or ()) / len(self.knots or (0,))
        return 0.0


TriggerKind = Literal["brake", "gap", "thw", "messages"]

TRIGGER_RANGES: dict[str, Range] = {
    "brake": Range(0.0, 50.0, "m/s^2"),
    "gap": Range(0.0, 10_000.0, "m"),
    "thw": Range(0.0, 100.0, "s"),
    "messages": Range(1.0, 1e9),
}
"""The threshold each trigger takes: braking harder than (m/s^2), a gap (m) or a time headway
(s) below, or a count of the preceding vehicle's messages."""


class Trigger(_Spec):
    """A condition that starts or stops an attack, read from what an attacker beside the road
    sees: ``brake`` (the preceding vehicle brakes harder than ``value`` m/s^2), ``gap`` (the gap
    to it falls below ``value`` m), ``thw`` (the ego's time headway falls below ``value`` s,
    the ego moving), ``messages`` (the preceding vehicle has sent ``value`` messages)."""

    error_header = "invalid trigger"

    when: TriggerKind
    value: float = Field(description=(
        "brake: m/s^2 within [0, 50]; gap: m within [0, 1e4]; thw: s within [0, 100]; "
        "messages: a count within [1, 1e9]"))

    @model_validator(mode="after")
    def _range(self) -> Trigger:
        why = TRIGGER_RANGES[self.when].problem(self.value)
        if why is None and self.when == "messages" and self.value != int(self.value):
            why = "a count of messages must be a whole number"
        if why is not None:
            raise field_error("value", self.value, f"a {self.when!r} trigger: {why}")
        return self


class AttackPart(_Spec):
    """What an attack does and when: the operation, frequency, bias, window, triggers and the
    mechanism. An :class:`AttackSpec` is one part with a name, and may combine a second."""

    error_header = "invalid attack spec"

    operation: Operation
    frequency: Frequency
    bias: Bias | None = None
    start_s: TimeS = Field(0.0, description=(
        f"start of the attack (s), within {range_text(0, MAX_TIME_S, 's')}"))
    end_s: PositiveTimeS | None = Field(None, description=(
        f"end of the attack (s), after start_s, within "
        f"{range_text(0, MAX_TIME_S, 's', lo_open=True)}; default: the end of the drive"))
    period_s: PeriodS | None = Field(None, description=(
        f"period of a cluster or discrete attack (s), within "
        f"{range_text(MIN_PERIOD_S, MAX_TIME_S, 's')}"))
    duration_s: PeriodS | None = Field(None, description=(
        f"length of each window (s), below period_s, within "
        f"{range_text(MIN_PERIOD_S, MAX_TIME_S, 's')}; a discrete window lasts at least one "
        "V2V period"))
    field: Literal["acceleration", "speed"] = "acceleration"
    mechanism: SerializeAsAny[MechanismParams]
    start_when: Trigger | None = Field(None, description=(
        "start when this happens, from start_s on (and before end_s); bias times count from "
        "then"))
    stop_when: Trigger | None = Field(None, description="stop for good when this happens")
    hold_s: PositiveTimeS | None = Field(None, description=(
        f"the window closes this long after it opens, within "
        f"{range_text(0, MAX_TIME_S, 's', lo_open=True)}"))

    @field_validator("mechanism", mode="before")
    @classmethod
    def _mechanism(cls, value: Any) -> MechanismParams:
        if isinstance(value, MechanismParams):
            return value
        if isinstance(value, str):
            get_mechanism(value)  # unknown name: a ValueError naming it and the known ones
            value = {"kind": value}
        if not isinstance(value, dict):
            raise ValueError("mechanism must be a name or a mapping with 'kind'")
        kind = value.get("kind", NOT_GIVEN)
        if not isinstance(kind, str):
            raise field_error("kind", kind, "mechanism needs a 'kind' (one of: "
                              + ", ".join(sorted(MECHANISMS)) + ")")
        try:
            mech = get_mechanism(kind)
        except ValueError as err:
            raise field_error("kind", kind, str(err)) from None
        return mech.params_model.model_validate(value)

    @model_validator(mode="after")
    def _check(self) -> AttackPart:
        mech = get_mechanism(self.mechanism.kind)
        if self.operation not in mech.operations:
            raise field_error(
                "operation", self.operation,
                f"mechanism {mech.name!r} cannot perform operation {self.operation!r} "
                f"(it can: {', '.join(sorted(mech.operations))})"
            )
        if self.frequency in ("cluster", "discrete") and self.period_s is None:
            raise field_error("period_s", NOT_GIVEN, f"a {self.frequency} attack needs period_s")
        if self.frequency == "cluster" and self.duration_s is None:
            raise field_error("duration_s", NOT_GIVEN, "a cluster attack needs duration_s")
        if self.frequency in ("cluster", "discrete") and self.duration_s is not None and (
                self.duration_s >= self.period_s):  # type: ignore[operator]
            raise field_error("duration_s", self.duration_s,
                              f"a {self.frequency} attack needs duration_s < period_s "
                              f"(period_s = {self.period_s!r})")
        if self.frequency == "continuous":
            for name in ("period_s", "duration_s"):
                if getattr(self, name) is not None:
                    raise field_error(name, getattr(self, name),
                                      "a continuous attack takes no period_s or duration_s")
        if self.end_s is not None and self.end_s <= self.start_s:
            raise field_error("end_s", self.end_s,
                              f"end_s must be after start_s (start_s = {self.start_s!r})")
        needs_bias = mech.requires_bias(self)
        if needs_bias and self.bias is None:
            raise field_error("bias", NOT_GIVEN,
                              f"a {self.operation} attack by {mech.name!r} needs a bias")
        if not needs_bias and self.bias is not None:
            raise field_error("bias", self.bias.model_dump(exclude_none=True),
                              f"{mech.name!r} with operation {self.operation!r} takes no bias "
                              "(it does not change payload values)")
        if isinstance(self.mechanism, ReplayParams):
            self._check_replay(self.mechanism)
        return self

    def _check_replay(self, p: ReplayParams) -> None:
        """A replay of a chosen window needs it inside the replay buffer when it is sent."""
        if p.source_s is None:
            if p.loop_s is not None:
                raise field_error(("mechanism", "loop_s"), p.loop_s,
                                  "loop_s replays a chosen window: it needs source_s")
            return
        if p.delay_s is not None:
            raise field_error(("mechanism", "delay_s"), p.delay_s,
                              "give delay_s or source_s, not both")
        if self.start_when is not None:
            raise field_error(("mechanism", "source_s"), p.source_s,
                              "a chosen window is replayed at a chosen start_s, not at a "
                              "trigger (a triggered replay takes delay_s)")
        age = self.start_s - p.source_s
        if not MIN_DELAY_S <= age <= MAX_DELAY_S:
            raise field_error(("mechanism", "source_s"), p.source_s,
                              f"the replayed window must start {MIN_DELAY_S:g} to "
                              f"{MAX_DELAY_S:g} s before start_s (start_s = "
                              f"{self.start_s!r}): the replay buffer holds no more")
        if p.loop_s is not None:
            if p.loop_s > age:
                raise field_error(("mechanism", "loop_s"), p.loop_s,
                                  f"a looped window must have been sent before start_s "
                                  f"(at most start_s - source_s = {age:g} s)")
            if self.last_s() - p.source_s > MAX_DELAY_S:
                raise field_error("end_s", NOT_GIVEN if self.end_s is None else self.end_s,
                                  f"a looped replay must end (end_s or start_s + hold_s) at "
                                  f"most {MAX_DELAY_S:g} s after source_s ({p.source_s!r} "
                                  "s): the replay buffer holds no more")

    def last_s(self) -> float:
        """The latest time the window can be open (s; inf when open-ended)."""
        end = self.end_s if self.end_s is not None else float("inf")
        return end if self.hold_s is None or self.start_when else min(
            end, self.start_s + self.hold_s)

    def replay_age_s(self) -> float | None:
        """The age of the oldest message this part replays (s), or None if it replays none:
        the replay buffer must still hold it at the world's V2V rate."""
        p = self.mechanism
        if not isinstance(p, ReplayParams):
            return None
        if p.source_s is None:
            return p.delay_s if p.delay_s is not None else DEFAULT_DELAY_S
        if p.loop_s is None:
            return self.start_s - p.source_s
        return self.last_s() - p.source_s


class AttackSpec(AttackPart):
    """One attack of a campaign: a named :class:`AttackPart`, optionally combined with a
    second part that runs beside it (for example jamming, then forged messages)."""

    name: str = Field(min_length=1, max_length=200)
    impact: Impact | None = None
    combine: AttackPart | None = Field(None, description=(
        "a second mechanism in the same attack, with its own window and triggers; it acts "
        "after the first on each message"))
    description: str | None = None

    @model_serializer(mode="wrap")
    def _name_first(self, handler: SerializerFunctionWrapHandler) -> Any:
        """The name first when written out (campaign files read top-down)."""
        data = handler(self)
        if isinstance(data, dict) and "name" in data:
            return {"name": data.pop("name"), **data}
        return data

    @property
    def parts(self) -> tuple[AttackPart, ...]:
        """The attack and the part it combines, in the order they act."""
        return (self,) if self.combine is None else (self, self.combine)

    @property
    def scored_operation(self) -> Operation:
        """The operation detection is scored by: per message where any part forges or
        changes messages, per window only where every part prevents delivery."""
        ops = [p.operation for p in self.parts]
        return next((op for op in ops if op != "delivery_prevention"), "delivery_prevention")

    @property
    def derived_impact(self) -> Impact:
        """The targeted impact: given, or derived from the sign of the bias."""
        if self.impact is not None:
            return self.impact
        bias = self.bias if self.bias is not None or self.combine is None else self.combine.bias
        if bias is None:
            return "instability"
        m = bias.mean()
        if bias.kind != "sinusoidal" and abs(m) > 1e-12:
            return "collision" if m > 0 else "efficiency"
        return "instability"


class Campaign(_Spec):
    """A named list of attacks; for ``raccon evaluate``, also the worlds and the real leaders
    the attacks (and a benign run) are driven in.

    ``worlds``: named changes of the world (:class:`~raccon.world.config.WorldVariant`),
    each driven behind the synthetic leader instead of the unchanged world; ``leads``: real
    preceding vehicles, each driven in the unchanged world as well (``carma:RUN[:VEHICLE]``,
    ``ngsim:LANE[:ROW]``, or ``real`` for every real leader and preceding vehicle of the
    real data sets)."""

    error_header = "invalid campaign"

    attacks: list[AttackSpec] = Field(min_length=1)
    description: str | None = None
    worlds: list[WorldVariant] | None = Field(None, min_length=1)
    leads: list[str] | None = Field(None, min_length=1)

    def only(self, names: Sequence[str]) -> Campaign:
        """This campaign with only the attacks ``names``, in the campaign's order; a
        :class:`CampaignError` names the first one it lacks and some it has."""
        known = {a.name for a in self.attacks}
        missing = [n for n in names if n not in known]
        if missing:
            listed = ", ".join(repr(a.name) for a in self.attacks[:5])
            more = f" and {len(self.attacks) - 5} more" if len(self.attacks) > 5 else ""
            raise CampaignError(f"the campaign has no attack {missing[0]!r}; it has "
                                f"{listed}{more}")
        keep = set(names)
        return self.model_copy(update={"attacks": [a for a in self.attacks if a.name in keep]})

    @field_validator("leads")
    @classmethod
    def _lead_forms(cls, value: list[str] | None) -> list[str] | None:
        for item in value or []:
            kind = item.partition(":")[0]
            if item != "real" and kind not in ("carma", "ngsim"):
                raise ValueError(f"lead {item!r}: expected 'real', carma:RUN[:VEHICLE] or "
                                 "ngsim:LANE[:ROW]")
        return value

    @model_validator(mode="after")
    def _unique(self) -> Campaign:
        seen: dict[str, int] = {}
        for i, a in enumerate(self.attacks):
            if a.name in seen:
                raise field_error(("attacks", i, "name"), a.name,
                                  f"attack name {a.name!r} appears twice (also attacks"
                                  f"[{seen[a.name]}])")
            if a.name == "benign":
                raise field_error(("attacks", i, "name"), a.name,
                                  "'benign' is reserved for the run without attack")
            seen[a.name] = i
        names: dict[str, int] = {}
        for i, w in enumerate(self.worlds or []):
            if w.name in names:
                raise field_error(("worlds", i, "name"), w.name,
                                  f"world name {w.name!r} appears twice (also worlds"
                                  f"[{names[w.name]}])")
            names[w.name] = i
        return self


def _format_error(err: ValidationError, source: str) -> str:
    """``invalid campaign SOURCE:`` and one ``field: got VALUE; reason`` line per error."""
    return format_validation_error(err, f"invalid campaign {source}")


def parse_campaign(data: Any, source: str = "<data>") -> Campaign:
    """Validate already-parsed campaign data (a mapping with ``attacks``)."""
    if not isinstance(data, dict):
        raise CampaignError(f"invalid campaign {source}: the top level must be a mapping with "
                            "a list 'attacks'")
    try:
        return Campaign.model_validate(data)
    except ValidationError as err:
        raise CampaignError(_format_error(err, source)) from None


def campaign_from(spec: str) -> Campaign:
    """A campaign file path, or ``builtin:NAME`` for a suite shipped with raccon (what
    ``--attacks`` takes)."""
    if spec.startswith("builtin:"):
        return builtin_campaign(spec.split(":", 1)[1])
    return load_campaign(spec)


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
    except yaml.YAMLError as err:
        raise CampaignError(_yaml_error(p, err)) from None
    except json.JSONDecodeError as err:
        raise CampaignError(f"campaign file {p} is not valid JSON: line {err.lineno}, column "
                            f"{err.colno}: {err.msg}") from None
    return parse_campaign(data, str(p))


def _yaml_error(path: Path, err: yaml.YAMLError) -> str:
    """A YAML syntax error: file, line and column (1-based) and the problem on the first line,
    then PyYAML's account (with the context and a caret under the spot)."""
    mark = getattr(err, "problem_mark", None)
    where = f": line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
    problem = getattr(err, "problem", None)
    head = f"campaign file {path} is not valid YAML{where}" + (f": {problem}" if problem else "")
    detail = str(err).replace('"<unicode string>"', f'"{path}"')
    return f"{head}\n{detail}"


def builtin_campaign(name: str) -> Campaign:
    """A campaign shipped with the package (``raccon/suites/NAME.yaml``)."""
    from importlib import resources

    files = resources.files("raccon") / "suites"
    candidate = files / f"{name}.yaml"
    if not candidate.is_file():
        names = sorted(p.name[:-5] for p in files.iterdir() if p.name.endswith(".yaml"))
        raise CampaignError(f"no built-in campaign {name!r}; available: {', '.join(names)}")
    return parse_campaign(yaml.safe_load(candidate.read_text()), f"builtin:{name}")
