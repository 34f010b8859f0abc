#!/usr/bin/env python3
"""A controller that sends every kind of bad control, to check a bridge's validation.

It announces itself ready (and active) for each episode's spec by the spec's digest, as
`qloop control` does, and serves only measurements that name that digest. For each
measurement (episode e, step k) it answers, in this order on the run's control key: garbage
bytes (malformed), a control from another controller id (inactive-controller), episode e + 1
(wrong-episode), step k + 1 (future-step), one value fewer than the spec's controls (arity: no
value for a one-control model, one for a two-control one), the last control NaN (non-finite),
the last control above its bound (out-of-bounds), then the valid control (one value per
control), then other values for step k under its own id (conflicting, seen at the next step),
then the valid control again (repeated-step, likewise). Every --skip-every-th step it sends
nothing (missing).

Run it in place of `qloop control` against `qloop sim` and against a bridge: their Outcome
rejection counts must agree (docs/protocol.md, "Validation"). Like the connecting qloop nodes it
is a Zenoh client of the simulator's (or bridge's) listening session.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import queue
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import qloop_bridge as qb  # noqa: E402
import qloop_protocol as qp  # noqa: E402


def client_config(zenoh, endpoints):
    """A Zenoh client of `endpoints` that listens nowhere, scouting and gossip off (the
    connecting qloop nodes' configuration, transport/src/lib.rs)."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps(endpoints))
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    return conf


def main(argv=None):
    """Runs the controller from the command line; returns the exit status."""
    here = os.path.dirname(os.path.abspath(__file__))
    p = argparse.ArgumentParser(description="A qloop controller that sends one control of each bad kind per step.")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="endpoint to connect to [default: tcp/127.0.0.1:7447]")
    p.add_argument("--prefix", default="qloop", help="key prefix [default: qloop]")
    p.add_argument("--run", default="r0", help="run id [default: r0]")
    p.add_argument("--id", default="bad", help="this controller's id [default: bad]")
    p.add_argument("--schema", default=os.path.join(here, "qloop.pb"), metavar="F", help="FileDescriptorSet from `qloop schema -o F`")
    p.add_argument("--episodes", type=qb.positive(int), default=1, help="stop after this many episodes [default: 1]")
    p.add_argument("--skip-every", type=int, default=0, metavar="N", help="send nothing at steps k with k %% N == N - 1 [default: 0, never]")
    p.add_argument("--idle-s", type=qb.positive(float), default=30.0, help="give up after this long without a measurement [default: 30]")
    a = p.parse_args(sys.argv[1:] if argv is None else argv)
    for what, s in (("prefix", a.prefix), ("run", a.run), ("id", a.id)):
        if not qp.valid_chunk(s):
            p.error(f"--{what} {s!r} must be one key chunk")
    try:
        msgs = qp.Messages(a.schema)
        import zenoh
    except qp.SchemaError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except ImportError as e:
        print(f"error: {e}; pip install eclipse-zenoh==1.10.2", file=sys.stderr)
        return 1

    base = f"{a.prefix}/run/{a.run}"
    inbound: queue.Queue = queue.Queue()
    session = zenoh.open(client_config(zenoh, a.connect or [qb.DEFAULT_ENDPOINT]))
    try:
        cc = zenoh.CongestionControl.BLOCK
        control = session.declare_publisher(f"{base}/control", congestion_control=cc, express=True)
        status = session.declare_publisher(f"{a.prefix}/controller/{a.id}", congestion_control=cc, express=True)
        subscribers = [  # kept for the session's lifetime
            session.declare_subscriber(f"{base}/measurement", lambda s: inbound.put(("measurement", s.payload.to_bytes()))),
            session.declare_subscriber(f"{base}/spec", lambda s: inbound.put(("spec", s.payload.to_bytes()))),
        ]
        episode, digest, steps, axes, done = None, None, 0, [], 0
        while done < a.episodes:
            try:
                kind, payload = inbound.get(timeout=a.idle_s)
            except queue.Empty:
                print(f"error: no measurement for {a.idle_s} s; {done} episodes done", file=sys.stderr)
                return 1
            if kind == "spec":
                spec = msgs.decode(msgs.EpisodeSpec, payload)
                if spec is None or spec.run != a.run or spec.episode == episode:
                    continue
                episode, digest, steps = spec.episode, qp.spec_digest(payload), spec.steps
                # Every control's (min, max), control 1 first.
                axes = [(spec.lambda_min, spec.lambda_max)] + [(x.min, x.max) for x in spec.more_controls]
                st = msgs.ControllerStatus(
                    id=a.id, policy="misbehaving", run=a.run, active=True, episode=episode, step=0, spec_digest=digest
                )
                status.put(st.SerializeToString())
                continue
            m = msgs.decode(msgs.Measurement, payload)
            if m is None or m.episode != episode or m.spec_digest != digest:
                continue
            k = m.step
            if m.step == steps - 1:
                done += 1
            if a.skip_every > 0 and k % a.skip_every == a.skip_every - 1:
                continue
            v = 0.5 if k % 2 else -0.5
            valid = tuple(min(max(v, lo), hi) for lo, hi in axes)
            other = tuple(min(max(-v, lo), hi) for lo, hi in axes)

            def put(ep=episode, step=k, values=valid, who=a.id):
                c = msgs.Control(episode=ep, step=step, controller=who)
                getattr(c, "lambda").extend(values)
                control.put(c.SerializeToString())

            control.put(b"\xff\xff\xff")
            put(who=a.id + "-intruder")
            put(ep=episode + 1)
            put(step=k + 1)
            put(values=valid[:-1])
            put(values=valid[:-1] + (math.nan,))
            put(values=valid[:-1] + (axes[-1][1] + 1.0,))
            put()
            put(values=other)
            put()
        time.sleep(0.2)  # let the last puts leave before the session closes
        del subscribers
        print(json.dumps({"id": a.id, "episodes": done}))
        return 0
    finally:
        session.close()


if __name__ == "__main__":
    sys.exit(main())
