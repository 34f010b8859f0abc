#!/usr/bin/env python3
"""An example qloop lab bridge: takes the place of `qloop sim` on the wire.

It speaks the protocol of docs/protocol.md with the stock `eclipse-zenoh` (1.10.x) and
`protobuf` packages. The message classes are built at run time from the FileDescriptorSet that
`qloop schema -o qloop.pb` writes, so no protoc is needed.

Per episode it publishes the EpisodeSpec (repeated every 200 ms and answered by a queryable)
until the active controller announces itself ready on <prefix>/controller/<id>, then per step
publishes Measurement k (and Truth k when it has a model), waits for Control k, validates it
like qloop's simulator does, and holds it over interval k + 1. At the end of an episode it
publishes the Outcome and the LoopStats.

The measurement record comes from one of two sources:

- the built-in model (default): PHYSICS.md system 1, the driven qubit
  H = eps/2 sz + lambda/2 sx measured on c = sqrt(kappa) e^{-i phi} sigma_-, integrated with the
  Rouchon-Ralph Kraus map in pure Python (no numpy);
- a file (--replay F.csv): recorded dr values played back as they are (the controls are
  received, validated and reported, but cannot change a recorded record).

A JSON summary (--summary F or --json) reports per episode the controls accepted, late, missing
and rejected, and with the model the final fidelity of the true state.
"""

from __future__ import annotations

import argparse
import cmath
import csv
import importlib.util
import json
import logging
import math
import os
import queue
import random
import sys
import threading
import time
from dataclasses import dataclass, field

log = logging.getLogger("qloop-bridge")

#: Control rejection reasons, in the order qloop's simulator reports them (sim-node
#: control_check.rs, `Rejection::name`).
REJECTIONS = (
    "malformed",
    "wrong-episode",
    "repeated-step",
    "future-step",
    "arity",
    "non-finite",
    "out-of-bounds",
    "inactive-controller",
)

#: The paper's example initial state sqrt(7/12)|0> + sqrt(5/12)|1> as a Bloch vector (qloop's
#: default for the qubit).
PAPER_INITIAL = (2.0 * math.sqrt(35.0) / 12.0, 0.0, 1.0 / 6.0)


class BridgeError(Exception):
    """An error with a message for the user (printed without a traceback)."""


# ---------------------------------------------------------------------------------------------
# Messages from the descriptor set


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
        "ControllerStatus",
        "Timing",
        "History",
    )

    def __init__(self, path: str):
        try:
            from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
        except ImportError as e:
            raise BridgeError(f"the protobuf package is missing ({e}); pip install protobuf") from e
        try:
            with open(path, "rb") as f:
                data = f.read()
        except OSError as e:
            raise BridgeError(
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
            raise BridgeError(
                f"{path} is not the qloop.v1 FileDescriptorSet ({e}); rewrite it with `qloop schema -o {path}`"
            ) from e

    def decode(self, cls, payload: bytes):
        """The decoded message, or None when the payload is not a valid encoding of `cls`."""
        msg = cls()
        try:
            msg.ParseFromString(payload)
        except Exception:  # google.protobuf.message.DecodeError and friends
            return None
        return msg


# ---------------------------------------------------------------------------------------------
# The built-in model: PHYSICS.md system 1 in pure Python


def _mul(a, b):
    return [
        [a[0][0] * b[0][0] + a[0][1] * b[1][0], a[0][0] * b[0][1] + a[0][1] * b[1][1]],
        [a[1][0] * b[0][0] + a[1][1] * b[1][0], a[1][0] * b[0][1] + a[1][1] * b[1][1]],
    ]


def _dag(a):
    return [[a[0][0].conjugate(), a[1][0].conjugate()], [a[0][1].conjugate(), a[1][1].conjugate()]]


def density_from_bloch(r):
    """rho = (1 + x sx + y sy + z sz) / 2 in the basis |0>, |1> (sz = |0><0| - |1><1|)."""
    x, y, z = r
    return [[complex((1 + z) / 2), complex(x, -y) / 2], [complex(x, y) / 2, complex((1 - z) / 2)]]


def bloch_of(rho):
    """(x, y, z) = (<sx>, <sy>, <sz>) of a qubit density matrix."""
    return (2 * rho[0][1].real, -2 * rho[0][1].imag, (rho[0][0] - rho[1][1]).real)


class QubitModel:
    """The true state of the driven, measured qubit (PHYSICS.md, system 1), hbar = 1:

    H(lambda) = eps/2 sz + lambda/2 sx,  c = sqrt(kappa) e^{-i phi} sigma_-,  sigma_- = |0><1|,
    dr = Tr[(c + c^dag) rho] dt + dW / sqrt(eta),  dW ~ N(0, dt),

    integrated with the Rouchon-Ralph map (PRA 91, 012118, 2015), driven by dr:
    dy = sqrt(eta) dr, M = 1 - (iH + c^dag c / 2) dt + sqrt(eta) c dy + (eta/2) c^2 (dy^2 - dt)
    (c^2 = 0 here), rho' = [M rho M^dag + (1 - eta) c rho c^dag dt] / Tr[...].
    """

    def __init__(self, eps, kappa, eta, phi, dt, initial, rng):
        self.eps, self.kappa, self.eta, self.dt = eps, kappa, eta, dt
        self.s = math.sqrt(kappa) * cmath.exp(-1j * phi)  # c = s sigma_-
        self.rho = density_from_bloch(initial)
        self.rng = rng

    def record_mean(self):
        """Tr[(c + c^dag) rho] = 2 Re(s rho_10): the expected dr / dt."""
        return 2.0 * (self.s * self.rho[1][0]).real

    def advance(self, lam):
        """Integrates one interval under the held control `lam`; returns its record increment."""
        dw = self.rng.gauss(0.0, math.sqrt(self.dt))
        dr = self.record_mean() * self.dt + dw / math.sqrt(self.eta)
        self.step(lam, dr)
        return dr

    def step(self, lam, dr):
        """One Rouchon-Ralph step of rho under `lam`, given the record increment `dr`."""
        dt, eta, s, k = self.dt, self.eta, self.s, self.kappa
        dy = math.sqrt(eta) * dr
        # G = i H + c^dag c / 2, with c^dag c = kappa |1><1|.
        g = [[0.5j * self.eps, 0.5j * lam], [0.5j * lam, -0.5j * self.eps + 0.5 * k]]
        c = [[0j, s], [0j, 0j]]
        m = [[(i == j) - g[i][j] * dt + math.sqrt(eta) * c[i][j] * dy for j in range(2)] for i in range(2)]
        out = _mul(_mul(m, self.rho), _dag(m))
        # (1 - eta) dt c rho c^dag = (1 - eta) dt kappa rho_11 |0><0|.
        out[0][0] += (1.0 - eta) * dt * k * self.rho[1][1]
        tr = (out[0][0] + out[1][1]).real
        self.rho = [[v / tr for v in row] for row in out]

    def truth(self, target, energy_lambda):
        """Fidelity (1 + n.r)/2 to the pure target with Bloch vector n, <H(energy_lambda)>,
        the Bloch vector and the purity (1 + |r|^2)/2."""
        r = bloch_of(self.rho)
        fidelity = 0.5 * (1.0 + sum(a * b for a, b in zip(target, r)))
        energy = 0.5 * self.eps * r[2] + 0.5 * energy_lambda * r[0]
        purity = 0.5 * (1.0 + sum(a * a for a in r))
        return fidelity, energy, r, purity


# ---------------------------------------------------------------------------------------------
# Recorded measurement records


def read_record(path, steps):
    """Episodes of dr values from a file: a CSV with a header naming a `dr` column (and
    optionally an `episode` column that groups rows), or one number per line, cut into blocks
    of `steps`. Lines starting with '#' are skipped."""
    try:
        with open(path, newline="") as f:
            lines = [ln for ln in f if ln.strip() and not ln.lstrip().startswith("#")]
    except OSError as e:
        raise BridgeError(f"cannot read the record {path}: {e.strerror}") from e
    if not lines:
        raise BridgeError(f"{path} holds no dr values")

    def number(text, where):
        try:
            v = float(text)
        except ValueError:
            raise BridgeError(f"{path}: {where}: {text!r} is not a number") from None
        if not math.isfinite(v):
            raise BridgeError(f"{path}: {where}: dr must be finite, got {text!r}")
        return v

    first = lines[0].split(",")[0].strip()
    try:
        float(first)
        headerless = True
    except ValueError:
        headerless = False
    groups: list[list[float]] = []
    if headerless:
        values = [number(ln.strip(), f"line {i + 1}") for i, ln in enumerate(lines)]
        if len(values) % steps:
            raise BridgeError(f"{path}: {len(values)} values are not a whole number of episodes of --steps {steps}")
        groups = [values[i : i + steps] for i in range(0, len(values), steps)]
    else:
        reader = csv.DictReader(lines)
        if "dr" not in (reader.fieldnames or []):
            raise BridgeError(f"{path}: the header {reader.fieldnames} has no 'dr' column")
        by_episode = "episode" in reader.fieldnames
        current = None
        for i, row in enumerate(reader):
            where = f"row {i + 2}"
            v = number((row.get("dr") or "").strip(), where)
            if by_episode:
                ep = (row.get("episode") or "").strip()
                if ep != current:
                    groups.append([])
                    current = ep
                groups[-1].append(v)
            else:
                if not groups or len(groups[-1]) == steps:
                    groups.append([])
                groups[-1].append(v)
        if not by_episode and len(groups[-1]) != steps:
            raise BridgeError(f"{path}: the last episode has {len(groups[-1])} rows, not --steps {steps}")
    return groups


class ReplaySource:
    """Plays back one recorded episode's dr values (the control cannot change them)."""

    def __init__(self, drs):
        self.drs = drs
        self.k = 0

    def advance(self, lam):
        """The next recorded dr (`lam` is what the lab would apply; a file cannot react)."""
        dr = self.drs[self.k]
        self.k += 1
        return dr


# ---------------------------------------------------------------------------------------------
# The bridge


@dataclass
class Tally:
    """Counts of one episode, as in qloop's Outcome and LoopStats."""

    controls: int = 0
    late: int = 0
    missing: int = 0
    rejections: dict = field(default_factory=dict)
    latencies_us: list = field(default_factory=list)

    def reject(self, reason, step):
        log.warning("control rejected: %s (step %d)", reason, step)
        self.rejections[reason] = self.rejections.get(reason, 0) + 1


def valid_chunk(s):
    """One non-empty key chunk (messages/src/keys.rs `valid_chunk`)."""
    return bool(s) and not any(ch in s for ch in "/*$?# ")


class Bridge:
    """A Zenoh session speaking the simulator's side of the qloop protocol for one run."""

    def __init__(self, args, msgs: Messages):
        import zenoh

        self.args = args
        self.m = msgs
        base = f"{args.prefix}/run/{args.run}"
        self.keys = {leaf: f"{base}/{leaf}" for leaf in ("spec", "measurement", "control", "truth", "outcome", "stats", "active", "history")}
        self.inbound: queue.Queue = queue.Queue()
        self.lock = threading.Lock()
        self.active = args.controller
        self.current_spec: bytes | None = None

        conf = zenoh.Config.from_file(args.zenoh_config) if args.zenoh_config else zenoh.Config()
        if args.mode or not args.zenoh_config:
            conf.insert_json5("mode", json.dumps(args.mode or "peer"))
        listen = args.listen if (args.listen or args.connect or args.zenoh_config) else ["tcp/127.0.0.1:7447"]
        if listen:
            conf.insert_json5("listen/endpoints", json.dumps(listen))
        if args.connect:
            conf.insert_json5("connect/endpoints", json.dumps(args.connect))
        if args.multicast or not args.zenoh_config:
            conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(args.multicast)))
        self.session = zenoh.open(conf)
        cc = zenoh.CongestionControl.BLOCK
        self.pubs = {
            k: self.session.declare_publisher(self.keys[k], congestion_control=cc, express=True)
            for k in ("spec", "measurement", "truth", "outcome", "stats")
        }
        self.subs = [
            self.session.declare_subscriber(self.keys["control"], self._on_control),
            self.session.declare_subscriber(f"{args.prefix}/controller/*", self._on_status),
            self.session.declare_subscriber(self.keys["active"], self._on_active),
        ]
        self.queryable = self.session.declare_queryable(self.keys["spec"], self._on_spec_query)
        # The episode's measurements so far, for controllers that join mid-episode.
        self.history = self.m.History()
        self.history_queryable = self.session.declare_queryable(
            self.keys["history"], self._on_history_query
        )
        log.info("bridge serving run %s (listen %s, connect %s)", args.run, listen, args.connect)

    # Callbacks run on Zenoh's threads: they only decode and enqueue.

    def _on_control(self, sample):
        self.inbound.put(("control", sample.payload.to_bytes(), time.monotonic()))

    def _on_status(self, sample):
        st = self.m.decode(self.m.ControllerStatus, sample.payload.to_bytes())
        if st is None:
            log.warning("malformed controller status on %s ignored", sample.key_expr)
            return
        self.inbound.put(("status", st))

    def _on_active(self, sample):
        a = self.m.decode(self.m.Active, sample.payload.to_bytes())
        if a is None:
            log.warning("malformed active message ignored")
        elif not valid_chunk(a.controller):
            log.warning("invalid controller name %r on the active key ignored", a.controller)
        else:
            log.info("active controller set: %s", a.controller)
            with self.lock:
                self.active = a.controller

    def _on_spec_query(self, query):
        with self.lock:
            spec = self.current_spec
        if spec is not None:
            try:
                query.reply(self.keys["spec"], spec)
            except Exception as e:  # a query that went away
                log.warning("cannot answer spec query: %s", e)

    def _on_history_query(self, query):
        with self.lock:
            payload = self.history.SerializeToString()
        try:
            query.reply(self.keys["history"], payload)
        except Exception as e:  # a query that went away
            log.warning("cannot answer history query: %s", e)

    def _active(self):
        with self.lock:
            return self.active

    def _timing(self, compute_ns=0):
        t = self.m.Timing(sent_unix_ns=time.time_ns(), compute_ns=compute_ns)
        return t.SerializeToString()

    def close(self):
        """Undeclares everything and closes the session."""
        self.session.close()

    # The protocol

    def wait_for_controller(self, spec, spec_bytes):
        """Publishes the spec every 200 ms until the active controller (or, with none named, the
        first one) announces it is ready for this episode; False on --start-timeout-s."""
        with self.lock:
            self.current_spec = spec_bytes
        deadline = time.monotonic() + self.args.start_timeout_s
        while time.monotonic() < deadline:
            self.pubs["spec"].put(spec_bytes)
            resend = min(time.monotonic() + 0.2, deadline)
            while True:
                try:
                    item = self.inbound.get(timeout=max(0.0, resend - time.monotonic()))
                except queue.Empty:
                    break
                if item[0] != "status":
                    log.debug("control before the episode started ignored")
                    continue
                st = item[1]
                active = self._active()
                if st.run == self.args.run and st.episode == spec.episode and (st.id == active if active else st.active):
                    if active is None:
                        log.info("first ready controller becomes active: %s", st.id)
                        with self.lock:
                            self.active = st.id
                    return True
        return False

    def check(self, payload, episode, step, lo, hi):
        """(lambda, None) for a valid control of `step`, else (None, reason): the checks and
        their order of qloop's simulator (sim-node control_check.rs)."""
        c = self.m.decode(self.m.Control, payload)
        if c is None:
            return None, "malformed"
        active = self._active()
        if active is not None and c.controller != active:
            return None, "inactive-controller"
        if c.episode != episode:
            return None, "wrong-episode"
        if c.step < step:
            return None, "repeated-step"
        if c.step > step:
            return None, "future-step"
        values = getattr(c, "lambda")  # `lambda` is a Python keyword
        if len(values) != 1:
            return None, "arity"
        lam = values[0]
        if not math.isfinite(lam):
            return None, "non-finite"
        if not lo <= lam <= hi:
            return None, "out-of-bounds"
        return lam, None

    def run_episode(self, spec, source, model, writer):
        """Serves one episode after the handshake; returns (tally, fidelities, final energy)."""
        a = self.args
        realtime = a.clock == "realtime"
        period = a.period_us / 1e6
        lo, hi = spec.lambda_min, spec.lambda_max
        target = (spec.target.bloch.x, spec.target.bloch.y, spec.target.bloch.z)
        tally = Tally()
        fidelities = []
        energy = float("nan")
        lam = spec.initial_control
        last_answered = None
        with self.lock:
            self.history = self.m.History(episode=spec.episode)
        start = time.monotonic()
        for k in range(spec.steps):
            dr = source.advance(lam)
            t = (k + 1) * spec.dt
            if realtime:
                time.sleep(max(0.0, start + period * (k + 1) - time.monotonic()))
            meas = self.m.Measurement(episode=spec.episode, step=k, t=t, dr=[dr], applied=lam)
            with self.lock:
                self.history.measurements.append(meas)
            sent = time.monotonic()
            self.pubs["measurement"].put(meas.SerializeToString(), attachment=self._timing())
            if writer is not None:
                writer.writerow([spec.episode, k, repr(t), repr(dr), repr(lam)])
            if model is not None:
                fidelity, energy, r, purity = model.truth(target, spec.initial_control)
                fidelities.append(fidelity)
                truth = self.m.Truth(episode=spec.episode, step=k, t=t, fidelity=fidelity, energy=energy, purity=purity)
                truth.bloch.x, truth.bloch.y, truth.bloch.z = r
                setattr(truth, "lambda", lam)
                self.pubs["truth"].put(truth.SerializeToString())
            deadline = start + period * (k + 2) if realtime else sent + a.timeout_ms / 1e3
            answered = False
            while not answered:
                try:
                    item = self.inbound.get(timeout=max(0.0, deadline - time.monotonic()))
                except queue.Empty:
                    break
                if item[0] != "control":
                    continue
                _, payload, received = item
                value, why = self.check(payload, spec.episode, k, lo, hi)
                if why is None:
                    lam, answered, last_answered = value, True, k
                    tally.controls += 1
                    tally.latencies_us.append((received - sent) * 1e6)
                elif why == "repeated-step" and realtime:
                    # Realtime: a valid control that missed its interval is applied now, late,
                    # unless a later step's control was already applied.
                    c = self.m.decode(self.m.Control, payload)
                    late_value, late_why = self.check(payload, spec.episode, c.step, lo, hi)
                    if late_why is None and (last_answered is None or c.step > last_answered):
                        lam, last_answered = late_value, c.step
                        tally.late += 1
                        log.debug("late control of step %d applied at step %d", c.step, k)
                    else:
                        tally.reject("repeated-step", k)
                else:
                    tally.reject(why, k)
            if not answered:
                tally.missing += 1
                log.warning("no control for step %d in time; fallback %s applied", k, a.fallback)
                if a.fallback == "zero":
                    lam = min(max(0.0, lo), hi)
        return tally, fidelities, energy

    def finish_episode(self, spec, tally, fidelities, energy):
        """Publishes the Outcome and LoopStats of an episode; returns its summary row."""
        final_fidelity = fidelities[-1] if fidelities else float("nan")
        outcome = self.m.Outcome(
            episode=spec.episode,
            steps=spec.steps,
            final_fidelity=final_fidelity,
            final_energy=energy,
            late=tally.late,
            missing=tally.missing,
            rejected=sum(tally.rejections.values()),
        )
        for reason in REJECTIONS:
            if tally.rejections.get(reason):
                outcome.rejections.add(reason=reason, count=tally.rejections[reason])
        lat = sorted(tally.latencies_us)
        n = len(lat)

        def pct(p):
            return lat[min(n - 1, int(math.floor(p * (n - 1) + 0.5)))] if n else 0.0

        stats = self.m.LoopStats(
            episode=spec.episode,
            samples=n,
            latency_mean_us=sum(lat) / n if n else 0.0,
            latency_p50_us=pct(0.5),
            latency_p99_us=pct(0.99),
            latency_max_us=lat[-1] if n else 0.0,
        )
        self.pubs["outcome"].put(outcome.SerializeToString())
        self.pubs["stats"].put(stats.SerializeToString())
        return {
            "episode": spec.episode,
            "steps": spec.steps,
            "controls": tally.controls,
            "late": tally.late,
            "missing": tally.missing,
            "rejected": outcome.rejected,
            "rejections": {r: tally.rejections[r] for r in REJECTIONS if tally.rejections.get(r)},
            "final_fidelity": final_fidelity if fidelities else None,
            "latency_p50_us": stats.latency_p50_us,
            "latency_p99_us": stats.latency_p99_us,
        }


def make_spec(m: Messages, a, episode, steps, n_episodes):
    """The EpisodeSpec of one episode from the command line."""
    spec = m.EpisodeSpec(
        run=a.run,
        episode=episode,
        scheme=0,  # SCHEME_ROUCHON: what the built-in model integrates; controllers' filters use it too
        dt=a.dt,
        steps=steps,
        seed=a.seed,
        lambda_min=-a.lambda_max,
        lambda_max=a.lambda_max,
        initial_control=a.initial_control,
        clock=1 if a.clock == "realtime" else 0,
        fallback=1 if a.fallback == "zero" else 0,
        episodes=n_episodes,
    )
    if a.clock == "realtime":
        spec.period_us = a.period_us
    else:
        spec.timeout_us = a.timeout_ms * 1000
    q = spec.model.qubit
    q.eps, q.kappa, q.eta, q.phi = a.eps, a.kappa, a.eta, a.phi
    rho = density_from_bloch(a.init)
    spec.initial.dim, spec.initial.pure = 2, False
    spec.initial.re.extend([v.real for row in rho for v in row])
    spec.initial.im.extend([v.imag for row in rho for v in row])
    spec.target.bloch.x, spec.target.bloch.y, spec.target.bloch.z = a.target
    return spec


# ---------------------------------------------------------------------------------------------
# Command line


def bloch_arg(text):
    """A Bloch vector x,y,z with |r| <= 1."""
    parts = text.split(",")
    try:
        r = tuple(float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected numbers x,y,z, got {text!r}") from None
    if len(r) != 3 or not all(math.isfinite(v) for v in r):
        raise argparse.ArgumentTypeError(f"expected three finite numbers x,y,z, got {text!r}")
    if math.sqrt(sum(v * v for v in r)) > 1.0 + 1e-9:
        raise argparse.ArgumentTypeError(f"the Bloch vector {text!r} is longer than 1")
    return r


def positive(kind):
    def parse(text):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not (math.isfinite(v) and v > 0):
            raise argparse.ArgumentTypeError(f"must be positive, got {text!r}")
        return v

    return parse


def finite(text):
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
    return v


def parse_args(argv):
    here = os.path.dirname(os.path.abspath(__file__))
    p = argparse.ArgumentParser(
        description="Example qloop lab bridge: publishes a homodyne record over Zenoh in place of "
        "`qloop sim` and applies the controls of `qloop control`.",
        epilog="Listens on tcp/127.0.0.1:7447 unless --listen, --connect or --zenoh-config is given; "
        "then run e.g. `qloop control --policy greedy`. The protocol: docs/protocol.md.",
    )
    g = p.add_argument_group("zenoh and keys")
    g.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", help="endpoint to listen on (repeatable)")
    g.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="endpoint to connect to (repeatable)")
    g.add_argument("--mode", choices=["peer", "client", "router"], help="zenoh mode [default: peer]")
    g.add_argument("--zenoh-config", metavar="F", help="zenoh JSON5 config file (the flags above override it)")
    g.add_argument("--multicast", action="store_true", help="enable multicast scouting (off by default)")
    g.add_argument("--prefix", default="qloop", help="key prefix [default: qloop]")
    g.add_argument("--run", default="r0", help="run id [default: r0]")
    g.add_argument("--schema", default=os.path.join(here, "qloop.pb"), metavar="F", help="FileDescriptorSet written by `qloop schema -o F` [default: qloop.pb next to this script]")
    g = p.add_argument_group("episodes")
    g.add_argument("--episodes", type=positive(int), default=1, help="episodes to serve (model) [default: 1]")
    g.add_argument("--first-episode", type=int, default=0, help="index of the first episode [default: 0]")
    g.add_argument("--steps", type=positive(int), default=100, help="steps per episode [default: 100]")
    g.add_argument("--dt", type=positive(float), default=0.03, help="time step [default: 0.03]")
    g.add_argument("--seed", type=int, default=0, help="seed of the built-in model's noise [default: 0]")
    g.add_argument("--eps", type=finite, default=0.0, help="qubit detuning eps [default: 0]")
    g.add_argument("--kappa", type=positive(float), default=1.0, help="measured decay rate [default: 1]")
    g.add_argument("--eta", type=positive(float), default=0.7, help="detection efficiency in (0, 1] [default: 0.7]")
    g.add_argument("--phi", type=finite, default=0.0, help="local-oscillator phase [default: 0]")
    g.add_argument("--init", type=bloch_arg, default=PAPER_INITIAL, metavar="X,Y,Z", help="initial Bloch vector [default: the paper's sqrt(7/12)|0> + sqrt(5/12)|1>]")
    g.add_argument("--target", type=bloch_arg, default=(0.0, 1.0, 0.0), metavar="X,Y,Z", help="unit Bloch vector of the target [default: 0,1,0]")
    g.add_argument("--lambda-max", type=positive(float), default=4.0, help="controls lie in [-L, L] [default: 4]")
    g.add_argument("--initial-control", type=finite, default=0.0, help="control held over interval 0 [default: 0]")
    g.add_argument("--replay", metavar="F.csv", help="play this record back instead of running the model")
    g = p.add_argument_group("clock")
    g.add_argument("--clock", choices=["lockstep", "realtime"], default="lockstep", help="[default: lockstep]")
    g.add_argument("--timeout-ms", type=positive(int), default=1000, help="lockstep: wait for one control [default: 1000]")
    g.add_argument("--period-us", type=positive(int), default=1000, help="realtime: the step period [default: 1000]")
    g.add_argument("--fallback", choices=["hold", "zero"], default="hold", help="what a missing control becomes [default: hold]")
    g.add_argument("--controller", help="the active controller's id [default: the first that announces itself]")
    g.add_argument("--start-timeout-s", type=positive(float), default=30.0, help="wait for a ready controller per episode [default: 30]")
    g = p.add_argument_group("output")
    g.add_argument("--write-record", metavar="F.csv", help="write episode,step,t,dr,applied of every step")
    g.add_argument("--summary", metavar="F.json", help="write the JSON summary to this file")
    g.add_argument("--json", action="store_true", help="print the JSON summary on stdout")
    g.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    a = p.parse_args(argv)
    if a.eta > 1:
        p.error(f"--eta must lie in (0, 1], got {a.eta}")
    if abs(math.sqrt(sum(v * v for v in a.target)) - 1) > 1e-6:
        p.error("--target must be a unit Bloch vector (a pure state)")
    if abs(a.initial_control) > a.lambda_max:
        p.error("--initial-control must lie within [-lambda-max, lambda-max]")
    if a.first_episode < 0:
        p.error("--first-episode must be non-negative")
    for what, s in (("prefix", a.prefix), ("run", a.run), ("controller", a.controller)):
        if s is not None and not valid_chunk(s):
            p.error(f"--{what} {s!r} must be one key chunk (no '/', '*', '$', '?', '#' or spaces)")
    return a


def serve(a):
    """Runs the bridge; returns the summary."""
    msgs = Messages(a.schema)
    records = read_record(a.replay, a.steps) if a.replay else None
    if importlib.util.find_spec("zenoh") is None:
        raise BridgeError("the eclipse-zenoh package is missing; pip install eclipse-zenoh==1.10.2")
    n_episodes = len(records) if records is not None else a.episodes
    try:
        writer_file = open(a.write_record, "w", newline="") if a.write_record else None
    except OSError as e:
        raise BridgeError(f"cannot write {a.write_record}: {e.strerror}") from e
    writer = None
    if writer_file:
        writer = csv.writer(writer_file)
        writer.writerow(["episode", "step", "t", "dr", "applied"])
    try:
        bridge = Bridge(a, msgs)
    except Exception as e:
        if writer_file:
            writer_file.close()
        raise BridgeError(f"cannot open the zenoh session: {e}") from e
    rows = []
    try:
        for i in range(n_episodes):
            episode = a.first_episode + i
            steps = len(records[i]) if records is not None else a.steps
            spec = make_spec(msgs, a, episode, steps, n_episodes)
            if not bridge.wait_for_controller(spec, spec.SerializeToString()):
                raise BridgeError(
                    f"no controller ready for run {a.run} episode {episode} within {a.start_timeout_s} s "
                    f"(is `qloop control --run {a.run}` running and connected?)"
                )
            if records is not None:
                source, model = ReplaySource(records[i]), None
            else:
                rng = random.Random(f"qloop-bridge/{a.seed}/{episode}")
                model = QubitModel(a.eps, a.kappa, a.eta, a.phi, a.dt, a.init, rng)
                source = model
            tally, fidelities, energy = bridge.run_episode(spec, source, model, writer)
            row = bridge.finish_episode(spec, tally, fidelities, energy)
            log.info("episode %d: %s", episode, row)
            rows.append(row)
    finally:
        bridge.close()
        if writer_file:
            writer_file.close()
    finals = [r["final_fidelity"] for r in rows if r["final_fidelity"] is not None]
    return {
        "run": a.run,
        "source": "replay" if records is not None else "model",
        "clock": a.clock,
        "controller": bridge.active,
        "episodes": rows,
        "steps": sum(r["steps"] for r in rows),
        "controls": sum(r["controls"] for r in rows),
        "late": sum(r["late"] for r in rows),
        "missing": sum(r["missing"] for r in rows),
        "rejected": sum(r["rejected"] for r in rows),
        "mean_final_fidelity": sum(finals) / len(finals) if finals else None,
    }


def main(argv=None):
    a = parse_args(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(
        level=logging.DEBUG if a.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    try:
        summary = serve(a)
    except BridgeError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # zenoh errors at run time: a message, not a traceback
        if a.verbose:
            raise
        print(f"error: {type(e).__name__}: {e} (run with -v for the traceback)", file=sys.stderr)
        return 1
    text = json.dumps(summary)
    if a.summary:
        try:
            with open(a.summary, "w") as f:
                f.write(text + "\n")
        except OSError as e:
            print(f"error: cannot write {a.summary}: {e.strerror}", file=sys.stderr)
            return 1
    if a.json:
        print(text)
    else:
        print(
            f"{len(summary['episodes'])} episodes, {summary['steps']} steps: {summary['controls']} controls, "
            f"{summary['late']} late, {summary['missing']} missing, {summary['rejected']} rejected"
            + (f", mean final fidelity {summary['mean_final_fidelity']:.4f}" if summary["mean_final_fidelity"] is not None else ""),
            file=sys.stderr,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
