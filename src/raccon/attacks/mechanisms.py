"""Attack mechanisms: how an attack acts on the V2V message stream.

Each mechanism is registered by name (:data:`MECHANISMS`) with the taxonomy operations it can
realise (paper, Table I) and a small parameter model. It compiles an attack spec into the
engine's primitive channel actions (:mod:`raccon.world.layout`, ``ACT_*``):

* ``mutate``: change the payload of genuine messages in transit (falsification, MITM);
* ``inject``: add fabricated messages under the expected sender id with sequence numbers
  ahead of the genuine ones, so the receiver's freshness checks pass and genuine messages
  that follow are rejected as old (masquerade, MITM fabrication). The receiver's sequence
  window (:func:`raccon.world.channel._deliver`) bounds how far ahead: at most
  ``(t - t_held) * rate + SEQ_SLACK`` numbers (8 plus the messages the sender can have
  sent since the held one). A ``seq_jump`` inside it takes the stream over as intended
  (the default 1, and up to 8 at 10 Hz with the default phase); one beyond it is
  rejected (``ST_SEQ_JUMP``) and the genuine stream stays held, where an unbounded receiver
  would have been locked out for good (the forged counter gets in only if no genuine
  message is accepted while ``RESYNC_RUN`` forged ones arrive in a row, as after a sender
  restart, and the genuine stream takes it back the same way once the attack stops);
* ``replay``: re-send genuine payloads recorded ``delay_s`` earlier, with fresh sequence
  numbers and send times;
* ``drop``: stop delivery (jamming, misdirection);
* ``flood``: a burst of packets that crowds genuine messages out of a channel of limited
  capacity; with ``spoof_sender`` the burst also carries fake payloads under the expected id.

A user adds a mechanism by subclassing :class:`Mechanism` (and :class:`MechanismParams` for its
parameters) and calling :func:`register_mechanism`; the new name is then valid in campaign
files.

Parameter bounds (every message names the field, the value and the range):

* ``rate_hz`` (injected messages per second) within [0.01, 100] Hz: the injection interval is
  ``round(1 / (rate_hz * dt_s))`` control steps, which stays a small finite integer;
* ``burst_rate_hz`` (flood packets per second) within [1, 1e6] Hz;
* ``seq_jump`` within [1, 1e6] sequence numbers (beyond the receiver's window, about 9 at
  10 Hz, the fabricated messages are rejected: see ``inject`` above);
* ``phase_s`` (offset of the first injection after ``start_s``) within [0, 10] s;
* ``delay_s`` (age of replayed payloads) within [0.1, 50] s: at least one V2V period at the
  default 10 Hz (a shorter delay rounds to zero periods and replays the current message) and
  at most 500 periods, inside the replay buffer (``REPLAY_SLOTS`` = 512).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Annotated, ClassVar, Literal

import numpy as np
from pydantic import ConfigDict, Field

from raccon.validation_errors import NamedErrorsModel, Range
from raccon.world import layout as lay

if TYPE_CHECKING:
    from raccon.attacks.spec import AttackPart, AttackSpec

Operation = Literal["mutation", "fabrication", "delivery_prevention"]


class MechanismParams(NamedErrorsModel):
    """Parameters of a mechanism; ``kind`` names it. NaN and infinite numbers are refused."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)
    error_header = "invalid mechanism parameters"
    kind: str


class Mechanism:
    """Base class: turns an attack spec into a row of the engine's attack array."""

    name: ClassVar[str]
    operations: ClassVar[frozenset[str]]
    params_model: ClassVar[type[MechanismParams]]
    needs_bias: ClassVar[bool | None] = True  # None: depends on the parameters
    description: ClassVar[str] = ""

    def requires_bias(self, spec: AttackPart) -> bool:
        return bool(self.needs_bias)

    def encode(self, spec: AttackPart, row: np.ndarray) -> None:
        raise NotImplementedError


MECHANISMS: dict[str, Mechanism] = {}


def register_mechanism(mechanism: Mechanism) -> Mechanism:
    """Register a mechanism instance under its ``name``."""
    if mechanism.name in MECHANISMS:
        raise ValueError(f"a mechanism named {mechanism.name!r} is already registered")
    MECHANISMS[mechanism.name] = mechanism
    return mechanism


def get_mechanism(name: str) -> Mechanism:
    try:
        return MECHANISMS[name]
    except KeyError:
        raise ValueError(
            f"unknown mechanism {name!r}; registered: {', '.join(sorted(MECHANISMS))}"
        ) from None


# ---------------------------------------------------------------- parameter models
MIN_RATE_HZ, MAX_RATE_HZ = 0.01, 100.0
MIN_BURST_RATE_HZ, MAX_BURST_RATE_HZ = 1.0, 1e6
MAX_SEQ_JUMP = 1_000_000
MAX_PHASE_S = 10.0
MIN_DELAY_S, MAX_DELAY_S = 0.1, 50.0
DEFAULT_DELAY_S = 2.0

RateHz = Annotated[float, Range(MIN_RATE_HZ, MAX_RATE_HZ, "Hz")]
BurstRateHz = Annotated[float, Range(MIN_BURST_RATE_HZ, MAX_BURST_RATE_HZ, "Hz")]
SeqJump = Annotated[int, Range(1, MAX_SEQ_JUMP)]
PhaseS = Annotated[float, Range(0.0, MAX_PHASE_S, "s")]
DelayS = Annotated[float, Range(MIN_DELAY_S, MAX_DELAY_S, "s")]

_RATE_DOC = "injected messages per second, within [0.01, 100] Hz"
_SEQ_DOC = "how far ahead of the genuine sequence numbers, within [1, 1e6]"
_PHASE_DOC = "first injection this long after start_s, within [0, 10] s"


class PlainParams(MechanismParams):
    kind: Literal["falsification", "jamming", "misdirection"]


class FloodingParams(MechanismParams):
    kind: Literal["flooding"]
    burst_rate_hz: BurstRateHz = Field(2000.0, description=(
        "flood packets per second, within [1, 1e6] Hz"))
    spoof_sender: bool | None = None  # default: True for fabrication, False otherwise


class MasqueradeParams(MechanismParams):
    kind: Literal["masquerade"]
    rate_hz: RateHz = Field(10.0, description=_RATE_DOC)
    seq_jump: SeqJump = Field(1, description=_SEQ_DOC)
    phase_s: PhaseS = Field(0.05, description=_PHASE_DOC)


class ReplayParams(MechanismParams):
    kind: Literal["replay"]
    delay_s: DelayS | None = Field(None, description=(
        "age of the replayed payloads, within [0.1, 50] s (one V2V period at 10 Hz up to "
        f"500 periods, the replay buffer); default {DEFAULT_DELAY_S:g} s unless source_s"))
    source_s: Annotated[float, Range(0.0, 1e6, "s")] | None = Field(None, description=(
        "replay a chosen earlier window instead: the messages sent from source_s on "
        "(0.1 to 50 s before start_s), in place of delay_s"))
    loop_s: Annotated[float, Range(MIN_DELAY_S, MAX_DELAY_S, "s")] | None = Field(
        None, description=(
            "with source_s: replay only source_s .. source_s + loop_s, again and again "
            "(within [0.1, 50] s)"))
    rate_hz: RateHz = Field(10.0, description=_RATE_DOC)
    seq_jump: SeqJump = Field(1, description=_SEQ_DOC)
    phase_s: PhaseS = Field(0.05, description=_PHASE_DOC)


class MitmParams(MechanismParams):
    kind: Literal["mitm"]
    rate_hz: RateHz = Field(10.0, description=_RATE_DOC)
    seq_jump: SeqJump = Field(1, description=_SEQ_DOC)
    phase_s: PhaseS = Field(0.05, description=_PHASE_DOC)


# ---------------------------------------------------------------- encoding helpers
_BIAS = {"constant": lay.BIAS_CONSTANT, "linear": lay.BIAS_LINEAR,
         "sinusoidal": lay.BIAS_SINUSOIDAL, "random": lay.BIAS_RANDOM,
         "floor": lay.BIAS_FLOOR, "scale": lay.BIAS_SCALE, "piecewise": lay.BIAS_PIECEWISE}
_TRIG = {"brake": lay.TRIG_BRAKE, "gap": lay.TRIG_GAP, "thw": lay.TRIG_THW,
         "messages": lay.TRIG_MESSAGES}
_FREQ = {"continuous": lay.FREQ_CONTINUOUS, "cluster": lay.FREQ_CLUSTER,
         "discrete": lay.FREQ_DISCRETE}


def encode_common(spec: AttackPart, row: np.ndarray) -> None:
    """Window, triggers, frequency, bias and field: shared by every mechanism (``row`` is one
    stage of the engine's attack row)."""
    row[lay.A_FREQ] = _FREQ[spec.frequency]
    end = np.inf if spec.end_s is None else spec.end_s
    hold = np.inf if spec.hold_s is None else spec.hold_s
    row[lay.A_ARM] = spec.start_s
    row[lay.A_HOLD] = hold
    if spec.start_when is None:
        row[lay.A_START] = spec.start_s
        row[lay.A_END] = min(end, spec.start_s + hold)
    else:
        row[lay.A_START] = np.inf  # until the trigger fires
        row[lay.A_END] = end
        row[lay.A_TRIG] = _TRIG[spec.start_when.when]
        row[lay.A_TRIG_V] = spec.start_when.value
    if spec.stop_when is not None:
        row[lay.A_STOP] = _TRIG[spec.stop_when.when]
        row[lay.A_STOP_V] = spec.stop_when.value
    row[lay.A_PERIOD] = spec.period_s if spec.period_s is not None else np.inf
    row[lay.A_DURATION] = spec.duration_s if spec.duration_s is not None else 0.0
    row[lay.A_FIELD] = 0.0 if spec.field == "acceleration" else 1.0
    row[lay.A_SEQ_JUMP] = 1.0
    row[lay.A_RATE] = 10.0
    row[lay.A_PHASE] = 0.05
    if spec.bias is not None:
        row[lay.A_BIAS] = _BIAS[spec.bias.kind]
        row[lay.A_B] = spec.bias.b if spec.bias.b is not None else 0.0
        row[lay.A_F] = spec.bias.f if spec.bias.f is not None else 0.0
        row[lay.A_LOW] = spec.bias.low if spec.bias.low is not None else 0.0
        row[lay.A_HIGH] = spec.bias.high if spec.bias.high is not None else 0.0
        knots = spec.bias.knots or []
        row[lay.A_NKNOTS] = len(knots)
        for i, (t_s, value) in enumerate(knots):
            row[lay.A_KNOT_T + i] = t_s
            row[lay.A_KNOT_B + i] = value


def _injection(row: np.ndarray, rate_hz: float, seq_jump: int, phase_s: float) -> None:
    row[lay.A_ACTION] = lay.ACT_INJECT
    row[lay.A_RATE] = rate_hz
    row[lay.A_SEQ_JUMP] = seq_jump
    row[lay.A_PHASE] = phase_s


# ---------------------------------------------------------------- built-in mechanisms
class Falsification(Mechanism):
    name = "falsification"
    operations = frozenset({"mutation"})
    params_model = PlainParams
    description = "a rogue preceding vehicle reports false values in its own messages"

    def encode(self, spec: AttackPart, row: np.ndarray) -> None:
        row[lay.A_ACTION] = lay.ACT_MUTATE


class Mitm(Mechanism):
    name = "mitm"
    operations = frozenset({"mutation", "fabrication"})
    params_model = MitmParams
    description = "a man in the middle changes messages in transit or inserts its own"

    def encode(self, spec: AttackPart, row: np.ndarray) -> None:
        if spec.operation == "mutation":
            row[lay.A_ACTION] = lay.ACT_MUTATE
        else:
            p = spec.mechanism
            assert isinstance(p, MitmParams)
            _injection(row, p.rate_hz, p.seq_jump, p.phase_s)


class Masquerade(Mechanism):
    name = "masquerade"
    operations = frozenset({"mutation", "fabrication"})
    params_model = MasqueradeParams
    description = ("sends under the preceding vehicle's id; sequence numbers ahead of the "
                   "genuine ones make the receiver drop the genuine messages as old")

    def encode(self, spec: AttackPart, row: np.ndarray) -> None:
        p = spec.mechanism
        assert isinstance(p, MasqueradeParams)
        _injection(row, p.rate_hz, p.seq_jump, p.phase_s)


class Replay(Mechanism):
    name = "replay"
    operations = frozenset({"fabrication"})
    params_model = ReplayParams
    needs_bias = False
    description = "re-sends genuine payloads from delay_s ago with fresh sequence numbers"

    def encode(self, spec: AttackPart, row: np.ndarray) -> None:
        p = spec.mechanism
        assert isinstance(p, ReplayParams)
        _injection(row, p.rate_hz, p.seq_jump, p.phase_s)
        row[lay.A_ACTION] = lay.ACT_REPLAY
        row[lay.A_DELAY] = p.delay_s if p.delay_s is not None else DEFAULT_DELAY_S
        if p.source_s is not None:
            row[lay.A_SOURCE] = p.source_s
            row[lay.A_LOOP] = p.loop_s if p.loop_s is not None else 0.0


class Jamming(Mechanism):
    name = "jamming"
    operations = frozenset({"delivery_prevention"})
    params_model = PlainParams
    needs_bias = False
    description = "radio interference: no message gets through"

    def encode(self, spec: AttackPart, row: np.ndarray) -> None:
        row[lay.A_ACTION] = lay.ACT_DROP
        row[lay.A_DROP_CODE] = lay.ST_JAMMED


class Misdirection(Mechanism):
    name = "misdirection"
    operations = frozenset({"delivery_prevention"})
    params_model = PlainParams
    needs_bias = False
    description = "messages are routed away from the ego (for example a forged address)"

    def encode(self, spec: AttackPart, row: np.ndarray) -> None:
        row[lay.A_ACTION] = lay.ACT_DROP
        row[lay.A_DROP_CODE] = lay.ST_MISDIRECTED


class Flooding(Mechanism):
    name = "flooding"
    operations = frozenset({"fabrication", "delivery_prevention"})
    params_model = FloodingParams
    needs_bias = None
    description = ("a burst of packets beyond the channel's capacity crowds genuine messages "
                   "out; spoofed bursts also carry fake payloads under the expected id")

    def spoofed(self, spec: AttackPart) -> bool:
        p = spec.mechanism
        assert isinstance(p, FloodingParams)
        return p.spoof_sender if p.spoof_sender is not None else (
            spec.operation == "fabrication")

    def requires_bias(self, spec: AttackPart) -> bool:
        return self.spoofed(spec)

    def encode(self, spec: AttackPart, row: np.ndarray) -> None:
        p = spec.mechanism
        assert isinstance(p, FloodingParams)
        row[lay.A_ACTION] = lay.ACT_FLOOD
        row[lay.A_BURST] = p.burst_rate_hz
        row[lay.A_SPOOF] = 1.0 if self.spoofed(spec) else 0.0
        row[lay.A_SEQ_JUMP] = 1.0


for _m in (Falsification(), Mitm(), Masquerade(), Replay(), Jamming(), Misdirection(),
           Flooding()):
    register_mechanism(_m)


def _blank_stage(row: np.ndarray) -> None:
    """A stage that does nothing, with its state at its starting values."""
    row[lay.A_START] = 0.0
    row[lay.A_END] = np.inf
    row[lay.A_PERIOD] = np.inf
    row[lay.A_SENDER] = -1.0
    row[lay.A_HOLD] = np.inf
    row[lay.A_SOURCE] = -1.0
    row[lay.A_DISC_IDX] = -1.0
    row[lay.A_INJ_IDX] = -1.0


def compile_attack(spec: AttackSpec | None) -> np.ndarray:
    """The engine's attack row for ``spec``: its stages (the attack, then the part it combines)
    one after the other; all inactive (no attack) for ``None``."""
    row = np.zeros(lay.N_A)
    parts = [] if spec is None else [spec] + ([spec.combine] if spec.combine else [])
    for s in range(lay.N_STAGES):
        stage = row[s * lay.N_STAGE:(s + 1) * lay.N_STAGE]  # a view: writes go to row
        _blank_stage(stage)
        if s < len(parts):
            encode_common(parts[s], stage)
            get_mechanism(parts[s].mechanism.kind).encode(parts[s], stage)
    return row
