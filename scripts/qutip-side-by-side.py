#!/usr/bin/env python3
"""QuTiP's smesolve beside `qloop ensemble`, in one run on one machine.

The paper's qubit (docs/physics.md, system 1): H = lambda/2 sx with lambda = 0, the decay
c = sqrt(kappa) sigma_- (kappa = 1) measured by homodyne detection with efficiency eta = 0.7,
initial state sqrt(7/12)|0> + sqrt(5/12)|1>, dt = 0.03, Rouchon's scheme. QuTiP 5 takes an
inefficient channel as a measured part sqrt(eta) c and an unmeasured sqrt(1 - eta) c.

Both run TRAJ trajectories of STEPS steps and record <sx>, <sy>, <sz> at every step: QuTiP
serially (map="serial"), qloop on one thread (batched, the default), one thread one by one, and
all threads. The script prints the wall time of each (the whole qloop process, start-up
included), the ratios, and <sz> at t = 1 from both with their standard errors (they estimate
the same mean, with independent noise).

Usage: scripts/qutip-side-by-side.py [--traj 1000] [--steps 1000] [--qloop target/release/qloop]
Needs: pip install qutip==5.3.0 (numpy, scipy).
"""

import argparse
import json
import subprocess
import sys
import time

import numpy as np


def qutip_run(traj, steps, dt, eta, kappa):
    import qutip

    sm = qutip.destroy(2)
    psi0 = (np.sqrt(7 / 12) * qutip.basis(2, 0) + np.sqrt(5 / 12) * qutip.basis(2, 1)).unit()
    rho0 = qutip.ket2dm(psi0)
    h = 0.0 * qutip.sigmax()
    tlist = np.arange(steps + 1) * dt
    start = time.perf_counter()
    res = qutip.smesolve(
        h,
        rho0,
        tlist,
        c_ops=[np.sqrt((1 - eta) * kappa) * sm],
        sc_ops=[np.sqrt(eta * kappa) * sm],
        e_ops=[qutip.sigmax(), qutip.sigmay(), qutip.sigmaz()],
        ntraj=traj,
        options={
            "method": "rouchon",
            "dt": dt,
            "map": "serial",
            "progress_bar": False,
            "store_states": False,
            "keep_runs_results": True,
        },
    )
    seconds = time.perf_counter() - start
    k = check_step(steps, dt)
    sz = np.array([run[k] for run in res.runs_expect[2]]).real
    return seconds, qutip.__version__, sz.mean(), sz.std(ddof=1) / np.sqrt(traj)


def check_step(steps, dt):
    """The step at which the two means are compared: t = 1 (later the state has decayed to
    |0> on every trajectory and the check says nothing)."""
    return min(steps, round(1.0 / dt))


def qloop_run(qloop, traj, steps, threads, one_by_one):
    cmd = [qloop, "ensemble", "--traj", str(traj), "--steps", str(steps), "--threads", str(threads), "--json"]
    if one_by_one:
        cmd.append("--one-by-one")
    start = time.perf_counter()
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    seconds = time.perf_counter() - start
    return seconds, json.loads(out)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--traj", type=int, default=1000)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--qloop", default="target/release/qloop")
    args = ap.parse_args()
    dt, eta, kappa = 0.03, 0.7, 1.0
    n = args.traj * args.steps
    rows = []
    for label, threads, alone in [
        ("qloop ensemble, 1 thread (batched)", 1, False),
        ("qloop ensemble, 1 thread, --one-by-one", 1, True),
        ("qloop ensemble, all threads (batched)", 0, False),
    ]:
        seconds, report = qloop_run(args.qloop, args.traj, args.steps, threads, alone)
        rows.append((label, seconds, report))
    q_seconds, version, q_sz, q_sem = qutip_run(args.traj, args.steps, dt, eta, kappa)
    print(f"{args.traj} trajectories x {args.steps} steps, dt {dt}, eta {eta}, Rouchon; QuTiP {version} smesolve serial")
    print(f"{'run':45} {'wall s':>9} {'ns/traj-step':>13} {'QuTiP / this':>13}")
    print(f"{'QuTiP smesolve (map=serial)':45} {q_seconds:9.3f} {q_seconds / n * 1e9:13.1f} {1.0:13.1f}")
    for label, seconds, _ in rows:
        print(f"{label:45} {seconds:9.3f} {seconds / n * 1e9:13.1f} {q_seconds / seconds:13.1f}")
    k = check_step(args.steps, dt)
    curve = rows[0][2]["observables"]["sz"]
    sz, sz_sem = curve["mean"][k], curve["sem"][k]
    print(f"<sz> at t = {k * dt:.2f}: QuTiP {q_sz:.4f} +- {q_sem:.4f}, qloop {sz:.4f} +- {sz_sem:.4f} "
          f"(difference {abs(q_sz - sz) / np.hypot(q_sem, sz_sem):.1f} combined s.e.)")


if __name__ == "__main__":
    sys.exit(main())
