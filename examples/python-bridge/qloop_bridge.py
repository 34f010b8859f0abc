#!/usr/bin/env python3
"""An example qloop lab bridge: takes the place of `qloop sim` on the wire.

It speaks the protocol of docs/protocol.md with the stock `eclipse-zenoh` (1.10.x) and
`protobuf` packages. The message classes are built at run time from the FileDescriptorSet that
`qloop schema -o qloop.pb` writes, so no protoc is needed. The protocol's rules (spec digest,
readiness, who is active, swaps, control validation, tallies) are those of `qloop sim`, ported
in `qloop_protocol.py`; this file moves bytes between Zenoh and that session and runs the
record source.

Like `qloop sim`, the bridge is the one authority of its run. Per episode it publishes the
EpisodeSpec (every 200 ms, and answered by a queryable) until the active controller announces
itself ready for that spec's digest on <prefix>/controller/<id> (if the active controller stays
unready for min(start timeout / 2, 5 s) while another one is ready, the first ready one takes
over); then per step it publishes Measurement k, naming the active controller and the spec's
digest (and Truth k when it has a model), waits for Control k, validates it, and holds it over
interval k + 1. A swap is a query on <prefix>/run/<run>/swap, answered with a SwapReply naming
the step where the change takes effect; the change is announced on <prefix>/run/<run>/active
when it takes effect at a measurement. At the end of an episode it publishes the Outcome and the
LoopStats.

The measurement record comes from one of three sources:

- the built-in model (default): docs/physics.md, system 1, the driven qubit
  H = eps/2 sz + lambda/2 sx measured on c = sqrt(kappa) e^{-i phi} sigma_-, integrated with the
  Rouchon-Ralph Kraus map in pure Python (no numpy);
- the system of a spec file (--spec F.pb, from `qloop model --spec-out`): a model given by its
  operators, any number of record channels and of control Hamiltonians (a Control then carries
  one value per control, in the model file's [[controls]] order), integrated by the same map
  (OperatorModel), with the spec's loop delay;
- a file (--replay F.csv): recorded dr values played back as they are (the controls are
  received, validated and reported, but cannot change a recorded record).

A JSON summary (--summary F or --json) reports per episode the controls accepted, late, missing
and rejected, which controller was active from which step, and with the model the final
fidelity of the true state.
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
from collections import deque
from dataclasses import dataclass, field

from qloop_protocol import Messages, SchemaError, SimSession, valid_chunk

log = logging.getLogger("qloop-bridge")

#: Where the bridge listens unless told otherwise (as `qloop sim`).
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"

#: The paper's example initial state sqrt(7/12)|0> + sqrt(5/12)|1> as a Bloch vector (qloop's
#: default for the qubit).
PAPER_INITIAL = (2.0 * math.sqrt(35.0) / 12.0, 0.0, 1.0 / 6.0)


class BridgeError(Exception):
    """An error with a message for the user (printed without a traceback)."""


# ---------------------------------------------------------------------------------------------
# The built-in model: docs/physics.md, system 1 in pure Python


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
    """The true state of the driven, measured qubit (docs/physics.md, system 1), hbar = 1:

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
        """Integrates one interval under the held controls `lam` (a tuple of one value); returns
        its record increment."""
        dw = self.rng.gauss(0.0, math.sqrt(self.dt))
        dr = self.record_mean() * self.dt + dw / math.sqrt(self.eta)
        self.step(lam, dr)
        return dr

    def step(self, lam, dr):
        """One Rouchon-Ralph step of rho under the controls `lam` (one value: the qubit has one
        control), given the record increment `dr`."""
        x = lam[0]
        dt, eta, s, k = self.dt, self.eta, self.s, self.kappa
        dy = math.sqrt(eta) * dr
        # G = i H + c^dag c / 2, with c^dag c = kappa |1><1|.
        g = [[0.5j * self.eps, 0.5j * x], [0.5j * x, -0.5j * self.eps + 0.5 * k]]
        c = [[0j, s], [0j, 0j]]
        m = [[(i == j) - g[i][j] * dt + math.sqrt(eta) * c[i][j] * dy for j in range(2)] for i in range(2)]
        out = _mul(_mul(m, self.rho), _dag(m))
        # (1 - eta) dt c rho c^dag = (1 - eta) dt kappa rho_11 |0><0|.
        out[0][0] += (1.0 - eta) * dt * k * self.rho[1][1]
        tr = (out[0][0] + out[1][1]).real
        self.rho = [[v / tr for v in row] for row in out]

    def truth(self, target, energy_lambda):
        """Fidelity (1 + n.r)/2 to the pure target with Bloch vector n, <H(energy_lambda)>
        (`energy_lambda`: a tuple of one value), the Bloch vector and the purity (1 + |r|^2)/2."""
        r = bloch_of(self.rho)
        fidelity = 0.5 * (1.0 + sum(a * b for a, b in zip(target, r)))
        energy = 0.5 * self.eps * r[2] + 0.5 * energy_lambda[0] * r[0]
        purity = 0.5 * (1.0 + sum(a * a for a in r))
        return fidelity, energy, r, purity


# ---------------------------------------------------------------------------------------------
# Any model given by its operators (a spec's `custom` model, e.g. from a model file)


def _matmul(a, b):
    n, m, p = len(a), len(b), len(b[0])
    out = [[0j] * p for _ in range(n)]
    for i in range(n):
        row, ai = out[i], a[i]
        for k in range(m):
            v = ai[k]
            if v != 0:
                bk = b[k]
                for j in range(p):
                    row[j] += v * bk[j]
    return out


def _adjoint(a):
    return [[a[j][i].conjugate() for j in range(len(a))] for i in range(len(a[0]))]


def _add(a, b, s=1.0):
    return [[x + s * y for x, y in zip(ra, rb)] for ra, rb in zip(a, b)]


def _trace_with(op, rho):
    """Tr[op rho]."""
    n = len(rho)
    return sum(op[i][k] * rho[k][i] for i in range(n) for k in range(n))


def dense_of(sparse, dim):
    """The dense matrix of a qloop.v1.SparseOperator (entries at one position summed)."""
    if not (len(sparse.rows) == len(sparse.cols) == len(sparse.re) == len(sparse.im)):
        raise BridgeError("a SparseOperator's four lists differ in length")
    m = [[0j] * dim for _ in range(dim)]
    for r, c, re, im in zip(sparse.rows, sparse.cols, sparse.re, sparse.im):
        if r >= dim or c >= dim:
            raise BridgeError(f"operator entry ({r}, {c}) outside dimension {dim}")
        m[r][c] += complex(re, im)
    return m


def density_of(state):
    """The density matrix of a qloop.v1.StateData (a vector or a row-major matrix)."""
    n = state.dim
    if state.pure:
        v = [complex(a, b) for a, b in zip(state.re, state.im)]
        return [[v[i] * v[j].conjugate() for j in range(n)] for i in range(n)]
    return [[complex(state.re[i * n + j], state.im[i * n + j]) for j in range(n)] for i in range(n)]


class OperatorModel:
    """The true state of a model given by its operators (docs/protocol.md, `CustomModel`):
    H(lambda) = h_drift + lambda_1 h_control + sum_k lambda_k more_controls[k - 2] (one value
    per control Hamiltonian), channels (c_j, eta_j) in record order, integrated
    with the Rouchon-Ralph map of docs/physics.md for several channels,

    dy_j = sqrt(eta_j) dr_j,
    M = 1 - (iH + sum c^dag c / 2) dt + sum_j sqrt(eta_j) c_j dy_j + sum_{j<=k} q_jk K_jk,
    q_jj = dy_j^2 - dt, K_jj = eta_j c_j^2 / 2, q_jk = dy_j dy_k,
    K_jk = sqrt(eta_j eta_k) (c_j c_k + c_k c_j) / 2,
    rho' = [M rho M^dag + sum_j (1 - eta_j) c_j rho c_j^dag dt + sum_L L rho L^dag dt] / Tr[...]
    (the unmeasured dissipators L also enter M through sum L^dag L / 2),

    each record increment dr_j = Tr[(c_j + c_j^dag) rho] dt + dW_j / sqrt(eta_j). Dense and in
    pure Python: for the small systems a bridge example serves.
    """

    def __init__(self, custom, dt, initial, rng):
        n = custom.dim
        if not 1 <= n <= 64:
            raise BridgeError(f"the example bridge integrates models of dimension <= 64, not {n}")
        if not custom.channels:
            raise BridgeError("the model has no measured channel")
        self.dim, self.dt, self.rng = n, dt, rng
        self.h0 = dense_of(custom.h_drift, n)
        # The control Hamiltonians, control 1 first.
        self.hs = [dense_of(h, n) for h in [custom.h_control, *custom.more_controls]]
        self.c = [dense_of(ch.op, n) for ch in custom.channels]
        self.etas = [ch.eta for ch in custom.channels]
        self.cd = [_adjoint(c) for c in self.c]
        self.record_ops = [_add(c, cd) for c, cd in zip(self.c, self.cd)]
        # Unmeasured dissipators L: D[L] rho, no record.
        self.l = [dense_of(d, n) for d in custom.dissipators]
        self.ld = [_adjoint(l) for l in self.l]
        cdc = [[0j] * n for _ in range(n)]
        for c, cd in zip(self.c + self.l, self.cd + self.ld):
            cdc = _add(cdc, _matmul(cd, c))
        self.cdc = cdc
        self.k = {}
        for j in range(len(self.c)):
            for k in range(j, len(self.c)):
                s = math.sqrt(self.etas[j] * self.etas[k]) / 2.0
                sym = _matmul(self.c[j], self.c[j]) if j == k else _add(_matmul(self.c[j], self.c[k]), _matmul(self.c[k], self.c[j]))
                self.k[(j, k)] = [[s * v for v in row] for row in sym]
        self.observables = [dense_of(o.op, n) for o in custom.observables[:3]]
        self.qubit = custom.qubit
        self.energy_control = custom.energy_control if custom.HasField("energy_control") else None
        if initial.dim != n:
            raise BridgeError(f"the initial state has dimension {initial.dim}, the model {n}")
        self.rho = density_of(initial)

    def record_mean(self):
        """Tr[(c_j + c_j^dag) rho] for every channel: the expected dr_j / dt."""
        return [_trace_with(r, self.rho).real for r in self.record_ops]

    def hamiltonian(self, lam):
        """H(lambda) = h_drift + sum_k lambda_k H_k, `lam` holding one value per control."""
        if len(lam) != len(self.hs):
            raise BridgeError(f"{len(lam)} control values for a model of {len(self.hs)} controls")
        h = self.h0
        for v, hk in zip(lam, self.hs):
            h = _add(h, hk, v)
        return h

    def advance(self, lam):
        """Integrates one interval under the controls `lam` (a tuple, one value per control);
        returns its record increments (one per channel)."""
        means = self.record_mean()
        dr = [m * self.dt + self.rng.gauss(0.0, math.sqrt(self.dt)) / math.sqrt(eta) for m, eta in zip(means, self.etas)]
        self.step(lam, dr)
        return dr

    def step(self, lam, dr):
        """One Rouchon-Ralph step under the controls `lam` given the increments `dr`."""
        n, dt = self.dim, self.dt
        dy = [math.sqrt(eta) * d for eta, d in zip(self.etas, dr)]
        h = self.hamiltonian(lam)
        m = [[(1.0 if i == j else 0.0) - (1j * h[i][j] + 0.5 * self.cdc[i][j]) * dt for j in range(n)] for i in range(n)]
        for j, c in enumerate(self.c):
            m = _add(m, c, math.sqrt(self.etas[j]) * dy[j])
        for (j, k), kk in self.k.items():
            q = dy[j] * dy[j] - dt if j == k else dy[j] * dy[k]
            m = _add(m, kk, q)
        out = _matmul(_matmul(m, self.rho), _adjoint(m))
        for c, cd, eta in zip(self.c, self.cd, self.etas):
            if eta < 1.0:
                out = _add(out, _matmul(_matmul(c, self.rho), cd), (1.0 - eta) * dt)
        for l, ld in zip(self.l, self.ld):
            out = _add(out, _matmul(_matmul(l, self.rho), ld), dt)
        tr = sum(out[i][i] for i in range(n)).real
        self.rho = [[v / tr for v in row] for row in out]

    def truth(self, target, energy_lambda):
        """Fidelity to `target` (a qloop.v1.Target: the reduced first qubit's for a Bloch one),
        <H(lambda)> at the model's energy control (the first control's value, the others 0) or
        else at `energy_lambda` (one value per control), the first three observables and the
        purity."""
        n = self.dim
        r = tuple(_trace_with(o, self.rho).real for o in self.observables)
        if target.WhichOneof("target") == "bloch":
            half = n // 2
            q = [[sum(self.rho[a * half + i][b * half + i] for i in range(half)) for b in range(2)] for a in range(2)]
            nb = (target.bloch.x, target.bloch.y, target.bloch.z)
            fidelity = 0.5 * (1.0 + sum(a * b for a, b in zip(nb, bloch_of(q))))
        else:
            v = [complex(a, b) for a, b in zip(target.pure.re, target.pure.im)]
            fidelity = sum(v[i].conjugate() * self.rho[i][j] * v[j] for i in range(n) for j in range(n)).real
        if self.energy_control is not None:
            h = _add(self.h0, self.hs[0], self.energy_control)
        else:
            h = self.hamiltonian(energy_lambda)
        energy = _trace_with(h, self.rho).real
        purity = sum((self.rho[i][j] * self.rho[j][i]).real for i in range(n) for j in range(n))
        return fidelity, energy, r, purity


# ---------------------------------------------------------------------------------------------
# Recorded measurement records


def read_record(path, steps, channels=1):
    """Episodes of dr values from a file: a CSV with a header naming a `dr` column (and
    optionally an `episode` column that groups rows), or one number per line, cut into blocks
    of `steps`. Lines starting with '#' are skipped. With several record channels each `dr`
    cell holds one value per channel joined by ';' (what --write-record writes), and each step's
    dr is then a list."""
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
        if channels != 1:
            raise BridgeError(
                f"{path}: one number per line is a one-channel record; the spec has {channels} channels (write a CSV with a dr column, values joined by ';')"
            )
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
            cells = (row.get("dr") or "").strip().split(";")
            if len(cells) != channels:
                raise BridgeError(
                    f"{path}: {where}: {len(cells)} dr values, the spec has {channels} record channels"
                )
            values = [number(c.strip(), where) for c in cells]
            v = values[0] if channels == 1 else values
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
        """The next recorded dr (`lam`, the held controls, is what the lab would apply; a file
        cannot react)."""
        dr = self.drs[self.k]
        self.k += 1
        return dr


# ---------------------------------------------------------------------------------------------
# The bridge


@dataclass
class EpisodeTrace:
    """What the bridge keeps of one episode besides the session's tallies."""

    controls: int = 0
    latencies_us: list = field(default_factory=list)
    fidelities: list = field(default_factory=list)
    energy: float = float("nan")
    #: (first step, controller) each time the measurements named another active controller.
    active: list = field(default_factory=list)


def zenoh_config(zenoh, a):
    """The session's configuration and listen endpoints, as `qloop sim` makes them
    (transport/src/lib.rs): a peer that listens on tcp/127.0.0.1:7447 unless --listen,
    --connect or --zenoh-config is given, and nowhere it was not told to; multicast scouting
    and gossip off. The connecting qloop nodes are Zenoh clients of this peer, which routes
    between them (a recorder sees a controller's controls through it). A --zenoh-config file
    comes first and the flags override it."""
    conf = zenoh.Config.from_file(a.zenoh_config) if a.zenoh_config else zenoh.Config()
    if a.mode or not a.zenoh_config:
        conf.insert_json5("mode", json.dumps(a.mode or "peer"))
    listen = a.listen if (a.listen or a.connect or a.zenoh_config) else [DEFAULT_ENDPOINT]
    if listen or not a.zenoh_config:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    if a.connect:
        conf.insert_json5("connect/endpoints", json.dumps(a.connect))
    if a.multicast or not a.zenoh_config:
        conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(a.multicast)))
    if not a.zenoh_config:
        # Gossip would make peers open direct links to the addresses others advertise.
        conf.insert_json5("scouting/gossip/enabled", "false")
    return conf, listen


class Bridge:
    """A Zenoh session speaking the simulator's side of the qloop protocol for one run."""

    def __init__(self, args, msgs: Messages):
        import zenoh

        self.args = args
        self.m = msgs
        base = f"{args.prefix}/run/{args.run}"
        leaves = ("spec", "measurement", "control", "truth", "outcome", "stats", "active", "history", "swap")
        self.keys = {leaf: f"{base}/{leaf}" for leaf in leaves}
        self.inbound: queue.Queue = queue.Queue()
        # The session is shared by the loop and the queryables' threads.
        self.lock = threading.Lock()
        self.session = SimSession(msgs, args.run, args.controller, args.fallback, args.clock == "realtime")
        # The episode's measurements so far, for controllers that join mid-episode.
        self.history = msgs.History()

        conf, listen = zenoh_config(zenoh, args)
        self.zenoh = zenoh.open(conf)
        cc = zenoh.CongestionControl.BLOCK
        self.pubs = {
            k: self.zenoh.declare_publisher(self.keys[k], congestion_control=cc, express=True)
            for k in ("spec", "measurement", "truth", "outcome", "stats", "active")
        }
        self.subs = [
            self.zenoh.declare_subscriber(self.keys["control"], self._on_control),
            self.zenoh.declare_subscriber(f"{args.prefix}/controller/*", self._on_status),
        ]
        self.queryables = [
            self.zenoh.declare_queryable(self.keys["spec"], self._on_spec_query),
            self.zenoh.declare_queryable(self.keys["history"], self._on_history_query),
            self.zenoh.declare_queryable(self.keys["swap"], self._on_swap_query),
        ]
        log.info("bridge serving run %s (listen %s, connect %s)", args.run, listen, args.connect)

    # Callbacks run on Zenoh's threads: subscribers only enqueue (the loop decides, in arrival
    # order); queryables answer under the lock.

    def _on_control(self, sample):
        self.inbound.put(("control", sample.payload.to_bytes(), time.monotonic()))

    def _on_status(self, sample):
        self.inbound.put(("status", sample.payload.to_bytes()))

    def _reply(self, query, key, payload, what):
        try:
            query.reply(key, payload)
        except Exception as e:  # a query that went away
            log.warning("cannot answer %s query: %s", what, e)

    def _on_spec_query(self, query):
        with self.lock:
            spec = self.session.spec_bytes()
        if spec:
            self._reply(query, self.keys["spec"], spec, "spec")

    def _on_history_query(self, query):
        with self.lock:
            payload = self.history.SerializeToString()
        self._reply(query, self.keys["history"], payload, "history")

    def _on_swap_query(self, query):
        request = query.payload.to_bytes() if query.payload is not None else b""
        with self.lock:
            reply = self.session.on_swap(request)
        if reply.accepted:
            log.info("swap accepted: %s from episode %d step %d", reply.active, reply.episode, reply.step)
        else:
            log.warning("swap refused: %s", reply.reason)
        self._reply(query, self.keys["swap"], reply.SerializeToString(), "swap")

    def _timing(self, compute_ns=0):
        t = self.m.Timing(sent_unix_ns=time.time_ns(), compute_ns=compute_ns)
        return t.SerializeToString()

    def active(self):
        """The active controller (None until one is named or announces itself)."""
        with self.lock:
            return self.session.active

    def wait_for_controllers(self, wait_s=2.0, most_s=60.0):
        """After the run's last episode: keeps the session open until every controller that put
        a status for this run has said it served the last step (a status with step = steps),
        or `wait_s` passes without a status (`most_s` in all). Closing at once would drop the
        measurements still in flight to a standby that lags behind (`qloop sim` waits the same way)."""
        started = time.monotonic()
        deadline = started + wait_s
        while True:
            with self.lock:
                waiting = self.session.yet_to_finish()
            if not waiting:
                return
            left = deadline - time.monotonic()
            if left <= 0:
                log.info("controllers %s did not say they finished the run; ending without them", waiting)
                return
            try:
                item = self.inbound.get(timeout=left)
            except queue.Empty:
                continue
            if item[0] == "status":
                with self.lock:
                    self.session.on_status(item[1])
                deadline = min(time.monotonic() + wait_s, started + most_s)

    def close(self):
        """Undeclares everything and closes the session."""
        self.zenoh.close()

    # The protocol

    def _start_if_ready(self, hand_over_at):
        """Under the lock: hands the run over after the grace period if the active controller
        is not ready and another one is, and starts the episode when the active one is ready."""
        if time.monotonic() >= hand_over_at:
            who = self.session.hand_over()
            if who is not None:
                log.warning("the active controller is not ready; a ready controller takes over: %s", who)
        if self.session.can_start():
            self.session.start()
            return True
        return False

    def wait_until_ready(self, spec, spec_bytes):
        """Announces the spec (every 200 ms) until the active controller is ready for it; hands
        the run over to the first ready controller when the active one stays away for
        min(--start-timeout-s / 2, 5 s). False on --start-timeout-s."""
        with self.lock:
            self.session.begin(spec, spec_bytes)
            self.history = self.m.History(episode=spec.episode)
        started = time.monotonic()
        deadline = started + self.args.start_timeout_s
        hand_over_at = started + min(self.args.start_timeout_s / 2, 5.0)
        while time.monotonic() < deadline:
            self.pubs["spec"].put(spec_bytes)
            resend = time.monotonic() + 0.2
            while True:
                try:
                    item = self.inbound.get(timeout=max(0.0, min(resend, deadline) - time.monotonic()))
                except queue.Empty:
                    break
                if item[0] != "status":
                    log.debug("control before the episode started ignored")
                    continue
                with self.lock:
                    event = self.session.on_status(item[1])
                    if event.kind == "ready" and event.became_active:
                        log.info("first ready controller becomes active: %s", event.id)
                    elif event.kind == "wrong-spec":
                        log.warning(
                            "controller %s is ready for another spec of this episode (a second sender of specs?)",
                            event.id,
                        )
                    elif event.kind == "malformed":
                        log.warning("malformed controller status ignored")
                    if self._start_if_ready(hand_over_at):
                        return True
            with self.lock:
                if self._start_if_ready(hand_over_at):
                    return True
        return False

    def run_episode(self, spec, source, model, writer):
        """Serves one episode after the handshake; returns its trace."""
        a = self.args
        realtime = a.clock == "realtime"
        period = a.period_us / 1e6
        if isinstance(model, OperatorModel):
            target = spec.target
        else:
            target = (spec.target.bloch.x, spec.target.bloch.y, spec.target.bloch.z)
        trace = EpisodeTrace()
        # Controls are tuples, one value per control Hamiltonian (control 1 first).
        initial = (spec.initial_control,) + tuple(axis.initial for axis in spec.more_controls)
        lam = initial  # the newest accepted answer (or fallback)
        applied = lam  # the controls held over the interval
        # A loop delay K: each answer is held over the interval K after the next (docs/physics.md).
        pending = deque([initial] * spec.delay_steps)
        # A detector of finite bandwidth publishes y_k = a y_{k-1} + (1 - a) dr_k (docs/protocol.md).
        # A replayed record is what was published already: it is sent as it is.
        filtered = spec.detector_bandwidth > 0 and not isinstance(source, ReplaySource)
        pole = math.exp(-spec.detector_bandwidth * spec.dt) if filtered else None
        published = None
        start = time.monotonic()
        for k in range(spec.steps):
            dr = source.advance(applied)
            drs = dr if isinstance(dr, list) else [dr]
            if pole is not None:
                last = published or [0.0] * len(drs)
                published = [pole * y + (1.0 - pole) * d for y, d in zip(last, drs)]
                drs = published
            t = (k + 1) * spec.dt
            if realtime:
                time.sleep(max(0.0, start + period * (k + 1) - time.monotonic()))
            with self.lock:
                meas, announce = self.session.measurement(k, t, drs, applied)
                # In the history before it goes out: a controller that sees it and asks finds it.
                self.history.measurements.append(meas)
            if announce is not None:
                self.pubs["active"].put(announce.SerializeToString())
                log.info("active controller changed: %s from step %d", announce.controller, k)
            if not trace.active or trace.active[-1][1] != meas.active:
                trace.active.append((k, meas.active))
            sent = time.monotonic()
            self.pubs["measurement"].put(meas.SerializeToString(), attachment=self._timing())
            if writer is not None:
                writer.writerow([spec.episode, k, repr(t), ";".join(repr(d) for d in drs), ";".join(repr(v) for v in applied)])
            if model is not None:
                # The energy at the initial controls, as the Rust simulator's probe reports it.
                fidelity, trace.energy, r, purity = model.truth(target, initial)
                trace.fidelities.append(fidelity)
                truth = self.m.Truth(
                    episode=spec.episode, step=k, t=t, fidelity=fidelity, energy=trace.energy, purity=purity
                )
                truth.bloch.x, truth.bloch.y, truth.bloch.z = r
                setattr(truth, "lambda", applied[0])  # `lambda` is a Python keyword
                truth.more_lambda.extend(applied[1:])
                self.pubs["truth"].put(truth.SerializeToString())
            deadline = start + period * (k + 2) if realtime else sent + a.timeout_ms / 1e3
            while True:
                try:
                    item = self.inbound.get(timeout=max(0.0, deadline - time.monotonic()))
                except queue.Empty:
                    break
                if item[0] == "status":
                    # A controller that joins mid-episode becomes ready (a swap target).
                    with self.lock:
                        event = self.session.on_status(item[1])
                    if event.kind == "ready":
                        log.debug("controller ready mid-episode: %s", event.id)
                    continue
                _, payload, received = item
                with self.lock:
                    event = self.session.on_control(payload)
                if event.kind == "accepted":
                    lam = event.lam
                    trace.controls += 1
                    trace.latencies_us.append((received - sent) * 1e6)
                    break
                if event.kind == "late":
                    lam = event.lam
                    log.debug("late control of step %d applied at step %d", event.step, k)
                elif event.kind == "rejected":
                    log.warning("control rejected: %s (step %d)", event.reason, k)
            with self.lock:
                if not self.session.answered():
                    lam = self.session.missing()
                    log.warning("no control for step %d in time; fallback %s applied", k, a.fallback)
            if pending:
                pending.append(lam)
                applied = pending.popleft()
            else:
                applied = lam
        return trace

    def finish_episode(self, spec, trace):
        """Publishes the Outcome and LoopStats of an episode; returns its summary row."""
        final_fidelity = trace.fidelities[-1] if trace.fidelities else float("nan")
        with self.lock:
            outcome = self.session.finish(final_fidelity, trace.energy)
        lat = sorted(trace.latencies_us)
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
            "controls": trace.controls,
            "late": outcome.late,
            "missing": outcome.missing,
            "rejected": outcome.rejected,
            "rejections": {r.reason: r.count for r in outcome.rejections},
            "active": [{"from_step": k, "controller": who} for k, who in trace.active],
            "final_fidelity": final_fidelity if trace.fidelities else None,
            "latency_p50_us": stats.latency_p50_us,
            "latency_p99_us": stats.latency_p99_us,
        }


def read_spec_file(m: Messages, path):
    """The EpisodeSpec in `path` (written by `qloop model --spec-out`): its model must be one this
    bridge integrates (`custom`, given by its operators, or `qubit`)."""
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as e:
        raise BridgeError(f"cannot read the spec {path}: {e.strerror}") from e
    spec = m.decode(m.EpisodeSpec, data)
    if spec is None:
        raise BridgeError(f"{path} is not an encoded qloop.v1.EpisodeSpec (write it with `qloop model --spec-out`)")
    which = spec.model.WhichOneof("model")
    if which not in ("custom", "qubit"):
        raise BridgeError(
            f"{path}: the bridge integrates models given by their operators (or the qubit), not {which}; "
            "write the spec from a model file (`qloop model --model-file systems/... --spec-out`)"
        )
    if spec.steps < 1 or not spec.dt > 0:
        raise BridgeError(f"{path}: the spec needs steps >= 1 and dt > 0")
    hamiltonians = len(spec.model.custom.more_controls) if which == "custom" else 0
    if len(spec.more_controls) != hamiltonians:
        raise BridgeError(
            f"{path}: the spec bounds {1 + len(spec.more_controls)} controls, its model has {1 + hamiltonians}"
        )
    if spec.target_follows_drift:
        raise BridgeError(
            f"{path}: the spec's target follows the drift; this bridge reports the fidelity to a fixed target "
            "(serve it with `qloop sim --model-file`)"
        )
    return spec


def spec_from_file(m: Messages, a, base, episode, steps, n_episodes):
    """Episode `episode` of the spec file `base`: its model, timing, states, bounds and delay;
    the run, the episode count, the clock and the fallback from the command line."""
    spec = m.EpisodeSpec()
    spec.CopyFrom(base)
    spec.run, spec.episode, spec.episodes, spec.steps = a.run, episode, n_episodes, steps
    spec.clock = 1 if a.clock == "realtime" else 0
    spec.fallback = 1 if a.fallback == "zero" else 0
    spec.period_us = a.period_us if a.clock == "realtime" else 0
    spec.timeout_us = 0 if a.clock == "realtime" else a.timeout_ms * 1000
    return spec


def model_of(spec, rng):
    """The simulated system of `spec` (from a spec file)."""
    if spec.model.WhichOneof("model") == "custom":
        return OperatorModel(spec.model.custom, spec.dt, spec.initial, rng)
    q = spec.model.qubit
    return QubitModel(q.eps, q.kappa, q.eta, q.phi, spec.dt, bloch_of(density_of(spec.initial)), rng)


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
    """An argparse type: a finite number of `kind` above 0."""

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
    """An argparse type: a finite float."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
    return v


def parse_args(argv):
    """The command line, checked (argparse exits with status 2 on a bad one)."""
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
    g.add_argument("--spec", metavar="F.pb", help="serve the system of this spec (`qloop model --model-file M --spec-out F.pb`): its model (any model given by its operators, several record channels included), dt, steps, states, bounds and loop delay; the model flags above are then not used")
    g = p.add_argument_group("clock")
    g.add_argument("--clock", choices=["lockstep", "realtime"], default="lockstep", help="[default: lockstep]")
    g.add_argument("--timeout-ms", type=positive(int), default=1000, help="lockstep: wait for one control [default: 1000]")
    g.add_argument("--period-us", type=positive(int), default=1000, help="realtime: the step period [default: 1000]")
    g.add_argument("--fallback", choices=["hold", "zero"], default="hold", help="what a missing control becomes [default: hold]")
    g.add_argument("--controller", help="the active controller's id at start [default: the first ready one whose status says it is active]")
    g.add_argument("--start-timeout-s", type=positive(float), default=30.0, help="wait for the active controller to be ready, per episode; after half of it (at most 5 s) the first ready controller takes over [default: 30]")
    g = p.add_argument_group("output")
    g.add_argument("--write-record", metavar="F.csv", help="write episode,step,t,dr,applied of every step (several channels' dr and several controls' values joined by ';')")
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
    base = read_spec_file(msgs, a.spec) if a.spec else None
    channels = len(base.model.custom.channels) if base is not None and base.model.WhichOneof("model") == "custom" else 1
    records = read_record(a.replay, base.steps if base else a.steps, channels) if a.replay else None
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
            steps = len(records[i]) if records is not None else (base.steps if base else a.steps)
            if base is not None:
                spec = spec_from_file(msgs, a, base, episode, steps, n_episodes)
            else:
                spec = make_spec(msgs, a, episode, steps, n_episodes)
            if not bridge.wait_until_ready(spec, spec.SerializeToString()):
                raise BridgeError(
                    f"no controller ready for run {a.run} episode {episode} within {a.start_timeout_s} s "
                    f"(is `qloop control --run {a.run}` running and connected?)"
                )
            if records is not None:
                source, model = ReplaySource(records[i]), None
            else:
                rng = random.Random(f"qloop-bridge/{a.seed}/{episode}")
                if base is not None:
                    model = model_of(spec, rng)
                else:
                    model = QubitModel(a.eps, a.kappa, a.eta, a.phi, a.dt, a.init, rng)
                source = model
            trace = bridge.run_episode(spec, source, model, writer)
            row = bridge.finish_episode(spec, trace)
            log.info("episode %d: %s", episode, row)
            rows.append(row)
        bridge.wait_for_controllers()
    finally:
        bridge.close()
        if writer_file:
            writer_file.close()
    finals = [r["final_fidelity"] for r in rows if r["final_fidelity"] is not None]
    return {
        "run": a.run,
        "source": "replay" if records is not None else "model",
        "clock": a.clock,
        "controller": bridge.active(),
        "episodes": rows,
        "steps": sum(r["steps"] for r in rows),
        "controls": sum(r["controls"] for r in rows),
        "late": sum(r["late"] for r in rows),
        "missing": sum(r["missing"] for r in rows),
        "rejected": sum(r["rejected"] for r in rows),
        "mean_final_fidelity": sum(finals) / len(finals) if finals else None,
    }


def main(argv=None):
    """Runs the bridge from the command line; returns the exit status."""
    a = parse_args(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(
        level=logging.DEBUG if a.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    try:
        summary = serve(a)
    except (BridgeError, SchemaError) as e:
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
