"""The simulator's side of the qloop protocol, without Zenoh: bytes in, decisions out.

A port of the Rust `protocol::SimSession` (protocol/src/sim.rs), rule for rule, so that a lab
bridge is the one authority of its run exactly as `qloop sim` is:

- the episode's spec and its digest (`spec_digest`, FNV-1a 64 of the exact bytes published),
  which every Measurement carries;
- readiness: a `ControllerStatus` counts only if it names this run, this episode and this
  spec's digest; ready controllers form a set, in arrival order;
- authority: which controller is active (named in every Measurement), the hand-over to the
  first ready controller when the active one stays away, and swaps as requests answered with
  a `SwapReply` naming the step where the change takes effect;
- control validation with per-step roles, the fallback, and the Outcome's tallies.

`tests/python_bridge.rs` drives this class and the Rust `SimSession` with the same inputs and
requires the same decisions and byte-identical messages.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

#: Control rejection reasons, in the order of `Outcome.rejections` (Rust `Rejection::ALL`).
REJECTIONS = (
    "malformed",
    "wrong-episode",
    "repeated-step",
    "future-step",
    "arity",
    "non-finite",
    "out-of-bounds",
    "inactive-controller",
    "conflicting",
)

#: How many accepted controls are kept to tell a repeat from a conflict (Rust `trim`).
ACCEPTED_KEPT = 1024

_FNV_OFFSET = 0xCBF29CE484222325
_FNV_PRIME = 0x100000001B3
_U64 = (1 << 64) - 1


class SchemaError(Exception):
    """The FileDescriptorSet is missing, unreadable or not qloop's (a message for the user)."""


def spec_digest(spec_bytes: bytes) -> int:
    """FNV-1a (64 bit) of an encoded EpisodeSpec: the digest in `Measurement.spec_digest` and
    `ControllerStatus.spec_digest` (Rust `protocol::spec_digest`)."""
    h = _FNV_OFFSET
    for b in spec_bytes:
        h = ((h ^ b) * _FNV_PRIME) & _U64
    return h


def valid_chunk(s) -> bool:
    """One non-empty key chunk (Rust `messages::keys::valid_chunk`)."""
    return bool(s) and not any(ch in s for ch in "/*$?# ")


class Messages:
    """The qloop.v1 message classes, built at run time from an encoded FileDescriptorSet."""

    NAMES = (
        "EpisodeSpec",
        "Measurement",
        "Control",
        "Truth",
        "Outcome",
        "Rejection",
        "LoopStats",
        "Active",
        "SwapRequest",
        "SwapReply",
        "ControllerStatus",
        "Timing",
        "History",
    )

    def __init__(self, path: str):
        try:
            from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
        except ImportError as e:
            raise SchemaError(f"the protobuf package is missing ({e}); pip install protobuf") from e
        try:
            with open(path, "rb") as f:
                data = f.read()
        except OSError as e:
            raise SchemaError(
                f"cannot read the schema {path}: {e.strerror}; write it with `qloop schema -o {path}`"
            ) from e
        fds = descriptor_pb2.FileDescriptorSet()
        try:
            fds.ParseFromString(data)
            pool = descriptor_pool.DescriptorPool()
            for file in fds.file:
                pool.Add(file)
            for name in self.NAMES:
                desc = pool.FindMessageTypeByName(f"qloop.v1.{name}")
                if hasattr(message_factory, "GetMessageClass"):  # protobuf >= 4.21
                    cls = message_factory.GetMessageClass(desc)
                else:  # older protobuf
                    cls = message_factory.MessageFactory(pool).GetPrototype(desc)
                setattr(self, name, cls)
        except Exception as e:  # DecodeError, KeyError, TypeError: not our schema
            raise SchemaError(
                f"{path} is not the qloop.v1 FileDescriptorSet ({e}); rewrite it with `qloop schema -o {path}`"
            ) from e

    def decode(self, cls, payload: bytes):
        """The decoded message, or None when `payload` is not a valid encoding of `cls` by the
        rules of the Rust nodes' decoder (prost): besides what Python's parser refuses, a known
        field with the wrong wire type is an error there, while Python keeps it as an unknown
        field."""
        msg = cls()
        try:
            msg.ParseFromString(payload)
        except Exception:  # google.protobuf.message.DecodeError and friends
            return None
        if _has_mistyped_field(msg):
            return None
        return msg


def _has_mistyped_field(msg) -> bool:
    """Whether `msg` (or a message inside it) holds an unknown field whose number is one of its
    own fields: a known field sent with the wrong wire type."""
    try:
        from google.protobuf.unknown_fields import UnknownFieldSet
    except ImportError:  # protobuf < 4.22: no unknown-field access; nothing more to check
        return False
    known = msg.DESCRIPTOR.fields_by_number
    if any(f.field_number in known for f in UnknownFieldSet(msg)):
        return True
    from google.protobuf.message import Message

    for fd, value in msg.ListFields():
        if fd.message_type is None:
            continue
        values = [value] if isinstance(value, Message) else value  # one message, or a repeated field
        if any(_has_mistyped_field(v) for v in values):
            return True
    return False


# ---------------------------------------------------------------------------------------------
# What an input meant (the Rust `StatusEvent` and `ControlEvent`)


@dataclass(frozen=True)
class StatusEvent:
    """What a ControllerStatus meant: `kind` is "malformed", "ignored" (another run or episode,
    or no episode announced), "wrong-spec" (ready for a spec other than this one: not counted)
    or "ready"; `id` names the controller for the last two."""

    kind: str
    id: str = ""
    became_active: bool = False


@dataclass(frozen=True)
class ControlEvent:
    """What a Control meant: `kind` is "accepted" (the awaited control: hold `lam` over the next
    interval), "late" (realtime: an earlier unanswered step's control, applied from now on),
    "rejected" (counted, `reason` from REJECTIONS) or "outside" (before the episode started or
    after it ended: ignored, not counted). `lam` is a tuple, one value per control Hamiltonian."""

    kind: str
    step: int = 0
    lam: tuple = (0.0,)
    controller: str = ""
    reason: str = ""


OUTSIDE = ControlEvent("outside")


@dataclass
class _Episode:
    """The episode being served (Rust `Episode`)."""

    spec: object
    wire: bytes
    digest: int
    held: tuple  # one value per control Hamiltonian
    ready: list = field(default_factory=list)
    served_all: set = field(default_factory=set)  # said they served the last step
    previous: list = field(default_factory=list)  # ready for the previous episode
    started: bool = False
    finished: bool = False
    published: int = 0
    awaited: tuple | None = None  # (step, answered)
    last_answered: int | None = None
    accepted: deque = field(default_factory=deque)  # (step, value, controller)
    roles: list = field(default_factory=list)  # (from step, controller)
    rejections: dict = field(default_factory=dict)
    late: int = 0
    missing: int = 0

    def active_for(self, step):
        for start, who in reversed(self.roles):
            if start <= step:
                return who
        return None

    def reject(self, reason):
        self.rejections[reason] = self.rejections.get(reason, 0) + 1
        return ControlEvent("rejected", reason=reason)

    def axes(self):
        """Every control's (min, max): lambda_min and lambda_max, then `more_controls`."""
        return [(self.spec.lambda_min, self.spec.lambda_max)] + [(a.min, a.max) for a in self.spec.more_controls]

    def check(self, values):
        """The acceptance rule (Rust `EpisodeSpec::check_controls`): one value per control, each
        finite and within its bounds; (values, None) or (None, reason)."""
        axes = self.axes()
        if len(values) != len(axes):
            return None, "arity"
        for v, (lo, hi) in zip(values, axes):
            if not math.isfinite(v):
                return None, "non-finite"
            if not lo <= v <= hi:
                return None, "out-of-bounds"
        return tuple(values), None

    def remember(self, step, lam, controller):
        self.accepted.append((step, lam, controller))
        while len(self.accepted) > ACCEPTED_KEPT:
            self.accepted.popleft()


class SimSession:
    """One run as its simulator (or this bridge) keeps it; the rules of Rust `SimSession`.

    Not thread-safe: the bridge calls it under one lock from its loop and its queryables.
    """

    def __init__(self, msgs: Messages, run: str, active: str | None, fallback: str, realtime: bool):
        """Run `run`, with `active` as its active controller at start (None: the first controller
        that says it is ready and active); `fallback` is "hold" or "zero"."""
        self.m = msgs
        self.run = run
        self.fallback = fallback
        self.realtime = realtime
        self.active = active
        self.pending: str | None = None
        self.announced: str | None = None
        self.seen: set = set()  # every controller ever ready in this run
        self.heard: set = set()  # every controller that put a status naming this run
        self.episode: _Episode | None = None

    def begin(self, spec, wire: bytes):
        """Begins announcing an episode: `wire` is the encoded EpisodeSpec that will be published
        (its digest binds the measurements and readiness), `spec` the decoded message. A swap
        requested after the previous episode's last measurement takes effect here."""
        if self.pending is not None:
            self.active, self.pending = self.pending, None
        previous = self.episode.ready if self.episode is not None else []
        held = (spec.initial_control,) + tuple(a.initial for a in spec.more_controls)
        self.episode = _Episode(spec=spec, wire=wire, digest=spec_digest(wire), held=held, previous=list(previous))

    def spec_bytes(self) -> bytes:
        """The encoded spec being served (empty before the first episode)."""
        return self.episode.wire if self.episode else b""

    def digest(self) -> int | None:
        """The digest of the spec being served."""
        return self.episode.digest if self.episode else None

    def on_status(self, payload: bytes) -> StatusEvent:
        """Handles a ControllerStatus payload."""
        st = self.m.decode(self.m.ControllerStatus, payload)
        if st is None:
            return StatusEvent("malformed")
        if st.run == self.run and valid_chunk(st.id):
            self.heard.add(st.id)
        ep = self.episode
        if ep is None:
            return StatusEvent("ignored")
        if st.run != self.run or st.episode != ep.spec.episode or not valid_chunk(st.id):
            return StatusEvent("ignored")
        if st.spec_digest != ep.digest:
            return StatusEvent("wrong-spec", st.id)
        if st.id not in ep.ready:
            ep.ready.append(st.id)
        if st.step >= ep.spec.steps:
            ep.served_all.add(st.id)
        self.seen.add(st.id)
        became_active = self.active is None and st.active and not ep.started
        if became_active:
            self.active = st.id
        return StatusEvent("ready", st.id, became_active)

    def yet_to_finish(self) -> list:
        """The controllers that put a status for this run and have not yet said they served
        this episode's last step; after the run's last episode a bridge keeps its links open
        until this is empty (or a few seconds pass without a status), so that a lagging
        standby gets every measurement."""
        ep = self.episode
        if ep is None:
            return []
        return sorted(i for i in self.heard if i not in ep.served_all)

    def can_start(self) -> bool:
        """Whether the episode can start: the active controller is ready for its spec."""
        ep = self.episode
        return ep is not None and self.active is not None and not ep.started and self.active in ep.ready

    def hand_over(self) -> str | None:
        """When the active controller is not ready but another one is: makes the first ready
        controller active and returns it (the bridge calls this after the grace period)."""
        ep = self.episode
        if ep is None or ep.started or self.can_start() or not ep.ready:
            return None
        self.active = ep.ready[0]
        return self.active

    def start(self):
        """Starts the episode (after `can_start`)."""
        ep = self.episode
        if ep is not None:
            ep.started = True
            if self.active is not None:
                ep.roles.append((0, self.active))

    def measurement(self, step: int, t: float, dr, applied):
        """The Measurement of interval `step` (to be published next), naming the controller whose
        control `step` is accepted and the spec's digest, and the Active announcement when a
        pending swap takes effect here (else None). `applied` holds one value per control."""
        announce = None
        ep = self.episode
        if self.pending is not None:
            nxt, self.pending = self.pending, None
            if ep is not None:
                ep.roles.append((step, nxt))
            self.active = nxt
        if ep is not None and self.active is not None and self.active != self.announced:
            # Every change of the active controller is announced where it takes effect: a swap,
            # a swap before the episode, the first ready controller, a hand-over.
            announce = self.m.Active(controller=self.active, episode=ep.spec.episode, step=step)
            self.announced = self.active
        if ep is not None:
            ep.published = step + 1
            ep.awaited = (step, False)
        m = self.m.Measurement(
            episode=ep.spec.episode if ep else 0,
            step=step,
            t=t,
            dr=list(dr),
            applied=applied[0],
            more_applied=list(applied[1:]),
            active=self.active or "",
            spec_digest=ep.digest if ep else 0,
        )
        return m, announce

    def on_control(self, payload: bytes) -> ControlEvent:
        """Handles a Control payload against the awaited step; the checks and their order are
        those of `qloop sim`."""
        ep = self.episode
        if ep is None or ep.awaited is None or not ep.started or ep.finished:
            return OUTSIDE
        awaited, answered = ep.awaited
        c = self.m.decode(self.m.Control, payload)
        if c is None:
            return ep.reject("malformed")
        if ep.active_for(min(c.step, awaited)) != c.controller:
            return ep.reject("inactive-controller")
        if c.episode != ep.spec.episode:
            return ep.reject("wrong-episode")
        values = list(getattr(c, "lambda"))  # `lambda` is a Python keyword

        def value():
            return ep.check(values)

        if c.step > awaited:
            return ep.reject("future-step")
        if c.step < awaited or answered:
            for step, first, who in ep.accepted:
                if step == c.step and who == c.controller:
                    same = tuple(values) == first
                    return ep.reject("repeated-step" if same else "conflicting")
            unanswered = ep.last_answered is None or c.step > ep.last_answered
            if not (self.realtime and unanswered and c.step < awaited):
                return ep.reject("repeated-step")
            lam, why = value()
            if why is not None:
                return ep.reject(why)
            ep.held = lam
            ep.last_answered = c.step
            ep.late += 1
            ep.remember(c.step, lam, c.controller)
            return ControlEvent("late", step=c.step, lam=lam)
        lam, why = value()
        if why is not None:
            return ep.reject(why)
        ep.held = lam
        ep.last_answered = awaited
        ep.awaited = (awaited, True)
        ep.remember(awaited, lam, c.controller)
        return ControlEvent("accepted", step=awaited, lam=lam, controller=c.controller)

    def answered(self) -> bool:
        """Whether the awaited step has its control."""
        ep = self.episode
        return ep is not None and ep.awaited is not None and ep.awaited[1]

    def missing(self) -> tuple:
        """No control came in time for the awaited step: counts it missing and returns the
        fallback now held (every control 0, clipped to its bounds, under the zero rule)."""
        ep = self.episode
        if ep is None:
            return (0.0,)
        ep.missing += 1
        if self.fallback == "zero":
            ep.held = tuple(min(max(0.0, lo), hi) for lo, hi in ep.axes())
        return ep.held

    def held(self) -> tuple:
        """The controls held over the next interval."""
        return self.episode.held if self.episode else (0.0,)

    def on_swap(self, payload: bytes):
        """Handles a SwapRequest payload and returns the SwapReply. Accepted only for a
        controller ready for the current episode's spec; it takes effect at once before the
        episode starts (step 0), at the next measurement during it, and at step 0 of the next
        episode after its last measurement."""

        def refuse(reason, not_ready=False):
            return self.m.SwapReply(accepted=False, reason=reason, active=self.active or "", not_ready=not_ready)

        req = self.m.decode(self.m.SwapRequest, payload)
        if req is None:
            return refuse("malformed swap request")
        if not valid_chunk(req.controller):
            return refuse(f"invalid controller id {_debug_str(req.controller)}")
        ep = self.episode
        if ep is None:
            return refuse("no episode is being served yet")
        # Before the episode starts, a controller that was ready for the previous one is taken at
        # its word (the episode starts when it is ready, or the run is handed to a ready one).
        about_to_be = not ep.started and req.controller in ep.previous
        if req.controller not in ep.ready and not about_to_be:
            return refuse(
                f"controller {_debug_str(req.controller)} is not ready for episode {ep.spec.episode} of run {self.run} "
                "(it must be running and have announced itself ready for this spec)",
                not_ready=req.controller in self.seen,
            )
        if not ep.started:
            self.active, self.pending = req.controller, None
            episode, step = ep.spec.episode, 0
        elif ep.published >= ep.spec.steps:
            self.pending = req.controller
            episode, step = ep.spec.episode + 1, 0
        else:
            already = self.pending is None and self.active == req.controller
            self.pending = None if already else req.controller
            episode, step = ep.spec.episode, ep.published
        return self.m.SwapReply(accepted=True, reason="", active=req.controller, episode=episode, step=step)

    def finish(self, final_fidelity: float, final_energy: float):
        """Ends the episode: its Outcome, given the final numbers of the true state."""
        ep = self.episode
        if ep is None:
            return self.m.Outcome()
        ep.finished = True
        outcome = self.m.Outcome(
            episode=ep.spec.episode,
            steps=ep.spec.steps,
            final_fidelity=final_fidelity,
            final_energy=final_energy,
            late=ep.late,
            missing=ep.missing,
            rejected=sum(ep.rejections.values()),
        )
        for reason in REJECTIONS:
            if ep.rejections.get(reason):
                outcome.rejections.add(reason=reason, count=ep.rejections[reason])
        return outcome


def _debug_str(s: str) -> str:
    """`s` quoted as Rust's `{:?}` quotes a string (the swap refusals carry it): quotes,
    backslashes and control characters escaped (Rust also escapes other non-printable Unicode,
    which this leaves as it is)."""
    out = ['"']
    for ch in s:
        o = ord(ch)
        if ch == '"':
            out.append('\\"')
        elif ch == "\\":
            out.append("\\\\")
        elif ch == "\n":
            out.append("\\n")
        elif ch == "\r":
            out.append("\\r")
        elif ch == "\t":
            out.append("\\t")
        elif ch == "\0":
            out.append("\\0")
        elif o < 0x20 or o == 0x7F:
            out.append(f"\\u{{{o:x}}}")
        else:
            out.append(ch)
    out.append('"')
    return "".join(out)
