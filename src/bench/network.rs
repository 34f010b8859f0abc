//! The figures of the whole loop over Zenoh: lockstep latency against a raw Zenoh ping-pong,
//! and many runs at once (PaQS, the shipped transformer batched and not). They need both nodes,
//! so they live in the binary, the one crate that links both.

use super::paper_qubit_spec;
use anyhow::{Context, Result, anyhow, bail};
use controller_node::node::{ControllerConfig, serve as serve_controller};
use messages::keys::RunKeys;
use messages::{Wire, v1};
use physics::figures::{Figure, figure};
use physics::{EpisodeSpec, WienerNoise};
use policies::Policy;
use policies::{PaqsConfig, PolicyConfig, build};
use prost::Message;
use recordings::figures::{BENCH_CONTROLLER, measurement_bytes};
use sim_node::{ClockMode, SimConfig, serve as serve_sim};
use std::sync::mpsc::{RecvTimeoutError, channel};
use std::time::{Duration, Instant};
use zenoh::qos::CongestionControl;
use zenoh::{Session, Wait};

/// The nearest-rank percentile of sorted `v`, as the simulator's loop statistics (NaN for none).
fn percentile(sorted: &[f64], p: f64) -> f64 {
    physics::stats::percentile(sorted, p).unwrap_or(f64::NAN)
}

fn zerr(e: impl std::fmt::Display) -> anyhow::Error {
    anyhow!("zenoh: {e}")
}

/// Lockstep loop latencies: `sim_node::serve` and `controller_node::node::serve` (zero policy)
/// on sessions `sim` and `ctrl`; a warm-up episode of `warm` steps, then one of `steps` steps
/// whose loop statistics are returned, with the count of missing controls. `round` makes the
/// run's keys distinct from other rounds'.
fn lockstep_loop(
    sim: &Session,
    ctrl: &Session,
    steps: usize,
    warm: usize,
    round: usize,
) -> Result<(v1::LoopStats, u32)> {
    let keys = RunKeys::new("qloop", &format!("bench-loop-{round}"))?;
    let ccfg = ControllerConfig {
        keys: keys.clone(),
        id: BENCH_CONTROLLER.into(),
        episodes: Some(2),
        idle: Some(Duration::from_secs(5)),
        ..ControllerConfig::default()
    };
    let session = ctrl.clone();
    let controller = std::thread::spawn(move || {
        serve_controller(&session, &ccfg, build(&PolicyConfig::Zero), None)
    });
    let scfg = SimConfig {
        keys,
        clock: ClockMode::Lockstep {
            timeout: Duration::from_secs(1),
        },
        start_timeout: Duration::from_secs(10),
        controller: Some(BENCH_CONTROLLER.into()),
        ..SimConfig::default()
    };
    let specs = [
        paper_qubit_spec(warm, 11, 0)?,
        paper_qubit_spec(steps, 11, 1)?,
    ];
    let reports = serve_sim(sim, &scfg, &specs, None);
    let served = controller
        .join()
        .map_err(|_| anyhow!("loop benchmark: controller thread panicked"))?;
    let reports = reports.context("loop benchmark: simulator")?;
    served.map_err(|e| anyhow!("loop benchmark: controller: {e}"))?;
    let last = reports
        .last()
        .ok_or_else(|| anyhow!("loop benchmark: no episode served"))?;
    Ok((last.stats, last.outcome.missing))
}

/// Raw Zenoh round trips from session `a` to `b` and back with the loop's payloads: a
/// `Measurement` ping, answered in `b`'s subscriber callback by a `Control` pong (`put().wait()`,
/// `Block`, express). `warm` round trips, then `n` timed ones (publish on `a` to the pong's arrival
/// in `a`'s callback, as the simulator times the loop). Returns the sorted latencies in us and
/// the count of lost pings (each wait is bounded by 1 s). `round` makes the keys distinct from
/// other rounds'.
fn pingpong(
    a: &Session,
    b: &Session,
    n: usize,
    warm: usize,
    round: usize,
) -> Result<(Vec<f64>, u64)> {
    let (ping_key, pong_key) = (
        format!("qloop/bench/{round}/ping"),
        format!("qloop/bench/{round}/pong"),
    );
    let pong_pub = b
        .declare_publisher(pong_key.clone())
        .congestion_control(CongestionControl::Block)
        .express(true)
        .wait()
        .map_err(zerr)?;
    let _responder = b
        .declare_subscriber(ping_key.as_str())
        .callback(move |s| {
            let payload = s.payload().to_bytes();
            let step = v1::Measurement::decode_bytes(&payload).map_or(0, |m| m.step);
            let pong = v1::Control {
                episode: 1,
                step,
                lambda: vec![0.0],
                controller: BENCH_CONTROLLER.into(),
            }
            .encode_to_vec();
            if let Err(e) = pong_pub.put(pong).wait() {
                tracing::warn!(error = %e, "bench: cannot answer ping");
            }
        })
        .wait()
        .map_err(zerr)?;
    let (tx, rx) = channel::<(u64, Instant)>();
    let _pongs = a
        .declare_subscriber(pong_key.as_str())
        .callback(move |s| {
            let at = Instant::now();
            if let Ok(c) = v1::Control::decode_bytes(&s.payload().to_bytes()) {
                let _ = tx.send((c.step, at));
            }
        })
        .wait()
        .map_err(zerr)?;
    let ping_pub = a
        .declare_publisher(ping_key.clone())
        .congestion_control(CongestionControl::Block)
        .express(true)
        .wait()
        .map_err(zerr)?;
    // Declarations propagate asynchronously: ping until a pong comes back (bounded).
    let deadline = Instant::now() + Duration::from_secs(10);
    let probe = u64::MAX / 2;
    loop {
        ping_pub
            .put(measurement_bytes(probe, 0.1))
            .wait()
            .map_err(zerr)?;
        if rx.recv_timeout(Duration::from_millis(100)).is_ok() {
            break;
        }
        if Instant::now() > deadline {
            bail!("ping-pong benchmark: no pong within 10 s");
        }
    }
    std::thread::sleep(Duration::from_millis(50));
    while rx.try_recv().is_ok() {}
    let mut noise = WienerNoise::new(5, 0, 0.03);
    let (mut lat, mut lost) = (Vec::with_capacity(n), 0u64);
    for i in 0..(warm + n) as u64 {
        let ping = measurement_bytes(i, noise.standard_normal() * 0.03f64.sqrt());
        let sent = Instant::now();
        ping_pub.put(ping).wait().map_err(zerr)?;
        let timeout = sent + Duration::from_secs(1);
        loop {
            match rx.recv_timeout(timeout.saturating_duration_since(Instant::now())) {
                Ok((step, at)) if step == i => {
                    if i >= warm as u64 {
                        lat.push(at.duration_since(sent).as_secs_f64() * 1e6);
                    }
                    break;
                }
                Ok(_) => continue,
                Err(RecvTimeoutError::Timeout) => {
                    lost += 1;
                    break;
                }
                Err(RecvTimeoutError::Disconnected) => {
                    bail!("ping-pong benchmark: pong subscriber closed")
                }
            }
        }
    }
    if lat.is_empty() {
        bail!("ping-pong benchmark: every ping was lost");
    }
    lat.sort_by(f64::total_cmp);
    Ok((lat, lost))
}

/// What one load run measured.
struct Load {
    lost: u64,
    latencies_us: Vec<f64>,
    steps: usize,
    seconds: f64,
}

/// `policies.len()` lockstep runs at once, `episodes` of `steps` steps of the paper's qubit
/// each, served by one simulator session (one thread per run) and one controller session (one
/// policy per run), two sessions of this process over TCP loopback.
fn load_run(
    policies: Vec<Box<dyn Policy>>,
    id: &str,
    episodes: usize,
    steps: usize,
) -> Result<Load> {
    let runs = policies.len();
    let endpoint = transport::loopback_endpoint(transport::free_loopback_port()?);
    let sim_session = transport::ZenohOptions::listening(&endpoint)
        .open()
        .map_err(zerr)?;
    let ctrl_session = transport::ZenohOptions::connecting(&endpoint)
        .open()
        .map_err(zerr)?;
    let keys: Vec<RunKeys> = (0..runs)
        .map(|i| RunKeys::new("qloop", &format!("load-{i}")))
        .collect::<std::result::Result<_, _>>()?;
    let sims: Vec<SimConfig> = keys
        .iter()
        .map(|k| SimConfig {
            keys: k.clone(),
            clock: ClockMode::Lockstep {
                timeout: Duration::from_secs(5),
            },
            start_timeout: Duration::from_secs(30),
            controller: Some(id.into()),
            ..SimConfig::default()
        })
        .collect();
    let ctrls: Vec<ControllerConfig> = keys
        .iter()
        .map(|k| ControllerConfig {
            keys: k.clone(),
            id: id.into(),
            episodes: Some(episodes as u64),
            idle: Some(Duration::from_secs(60)),
            ..ControllerConfig::default()
        })
        .collect();
    let specs: Vec<Vec<EpisodeSpec>> = (0..runs as u64)
        .map(|i| {
            (0..episodes as u64)
                .map(|e| paper_qubit_spec(steps, 100 + i, e))
                .collect::<Result<Vec<_>>>()
        })
        .collect::<Result<_>>()?;
    let start = Instant::now();
    let (reports, served) = std::thread::scope(|scope| {
        let ctrl = scope
            .spawn(|| controller_node::node::serve_runs(&ctrl_session, &ctrls, policies, None));
        let reports = sim_node::serve_runs(&sim_session, &sims, &specs, None);
        (reports, ctrl.join())
    });
    let seconds = start.elapsed().as_secs_f64();
    let _ = ctrl_session.close().wait();
    let _ = sim_session.close().wait();
    let served = served.map_err(|_| anyhow!("controller threads panicked"))?;
    for r in served {
        r.map_err(zerr)?;
    }
    let mut load = Load {
        lost: 0,
        latencies_us: Vec::new(),
        steps: 0,
        seconds,
    };
    for r in reports {
        for e in r.map_err(zerr)? {
            load.lost += (e.outcome.missing + e.outcome.rejected) as u64;
            load.steps += e.applied.len();
            load.latencies_us.extend(e.latencies_us);
        }
    }
    load.latencies_us.sort_by(f64::total_cmp);
    Ok(load)
}

/// The load test: 100 lockstep runs x 1000 steps at once under PaQS (steps lost, round-trip
/// percentiles over every step of every run); and 100 runs of the shipped transformer with and
/// without the batching thread (aggregate steps per second).
pub(super) fn load_figures(scale: f64) -> Result<Vec<Figure>> {
    let runs = 100usize;
    let steps = ((1000.0 * scale) as usize).max(50);
    let paqs: Vec<Box<dyn Policy>> = (0..runs)
        .map(|_| build(&PolicyConfig::Paqs(PaqsConfig::default())))
        .collect();
    let l = load_run(paqs, "paqs", 1, steps)?;
    let note = format!(
        "{runs} lockstep runs x {steps} steps at once (one sim session, one thread per run; one controller session, one PaQS per run; TCP loopback); {} steps in {:.1} s",
        l.steps, l.seconds
    );
    let mut out = vec![
        figure(
            "load_lost_steps",
            l.lost as f64,
            "steps",
            &format!("{note}: missing + rejected controls; goal 0"),
        ),
        figure(
            "load_p50_us",
            percentile(&l.latencies_us, 0.5),
            "us",
            "same, round trip over every step of every run, median",
        ),
        figure(
            "load_p99_us",
            percentile(&l.latencies_us, 0.99),
            "us",
            "same, 99th percentile",
        ),
        figure(
            "load_steps_per_s",
            l.steps as f64 / l.seconds,
            "steps/s",
            "same, aggregate loop steps per second",
        ),
    ];
    let net = learning::registry::load_transformer(None)?;
    let t_steps = 100.min(net.net().config().context);
    let episodes = ((5.0 * scale).round() as usize).max(1);
    let mut rates = Vec::new();
    for batched in [true, false] {
        let server = if batched {
            Some(learning::BatchServer::start(net.net().clone())?)
        } else {
            None
        };
        let policies: Vec<Box<dyn Policy>> = (0..runs)
            .map(|_| {
                let p = net.clone();
                Box::new(match &server {
                    Some(s) => p.with_server(s.clone()),
                    None => p,
                }) as Box<dyn Policy>
            })
            .collect();
        let l = load_run(policies, "transformer", episodes, t_steps)?;
        rates.push(l.steps as f64 / l.seconds);
        let (name, how) = if batched {
            (
                "load_transformer_batched_steps_per_s",
                "one batching thread steps every run's network",
            )
        } else {
            (
                "load_transformer_unbatched_steps_per_s",
                "each run steps its own network in its subscriber callback",
            )
        };
        out.push(figure(
            name,
            rates[rates.len() - 1],
            "steps/s",
            &format!(
                "{runs} lockstep runs x {episodes} episodes x {t_steps} steps of the shipped transformer at once; {how}; p50 {:.0} us, p99 {:.0} us; {} lost",
                percentile(&l.latencies_us, 0.5),
                percentile(&l.latencies_us, 0.99),
                l.lost
            ),
        ));
    }
    out.push(figure(
        "load_transformer_batched_over_unbatched",
        rates[0] / rates[1],
        "x",
        "aggregate steps per second, batched / unbatched, same run",
    ));
    Ok(out)
}

/// Loop round trip over Zenoh against a raw ping-pong of the same payloads, on two sessions of
/// this process over TCP loopback. Three rounds, each a lockstep episode and a ping-pong of the
/// same length (alternating which goes first); each percentile is the least of the three rounds
/// (the least disturbed by other load, as the best-of-three timings above).
pub(super) fn loop_figures(scale: f64) -> Result<Vec<Figure>> {
    let n = ((5000.0 * scale) as usize).max(50);
    let warm = (n / 10).max(20);
    let rounds = 3;
    let port = transport::free_loopback_port()?;
    let endpoint = transport::loopback_endpoint(port);
    let a = transport::ZenohOptions::listening(&endpoint)
        .open()
        .map_err(zerr)?;
    let b = transport::ZenohOptions::connecting(&endpoint)
        .open()
        .map_err(zerr)?;
    let measured = (|| -> Result<_> {
        let mut loops = Vec::new();
        let mut pings = Vec::new();
        for round in 0..rounds {
            if round % 2 == 0 {
                loops.push(lockstep_loop(&a, &b, n, warm, round)?);
                pings.push(pingpong(&a, &b, n, warm, round)?);
            } else {
                pings.push(pingpong(&a, &b, n, warm, round)?);
                loops.push(lockstep_loop(&a, &b, n, warm, round)?);
            }
        }
        Ok((loops, pings))
    })();
    let _ = b.close().wait();
    let _ = a.close().wait();
    let (loops, pings) = measured?;
    let least = |v: &[f64]| v.iter().copied().fold(f64::INFINITY, f64::min);
    let list = |v: &[f64]| {
        v.iter()
            .map(|x| format!("{x:.1}"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let l50s: Vec<f64> = loops.iter().map(|(s, _)| s.latency_p50_us).collect();
    let l99s: Vec<f64> = loops.iter().map(|(s, _)| s.latency_p99_us).collect();
    let p50s: Vec<f64> = pings.iter().map(|(v, _)| percentile(v, 0.5)).collect();
    let p99s: Vec<f64> = pings.iter().map(|(v, _)| percentile(v, 0.99)).collect();
    let (l50, l99, pp50, pp99) = (least(&l50s), least(&l99s), least(&p50s), least(&p99s));
    let samples = loops.iter().map(|(s, _)| s.samples).min().unwrap_or(0);
    let missing: u32 = loops.iter().map(|(_, m)| m).sum();
    let lost: u64 = pings.iter().map(|(_, l)| l).sum();
    let pp_samples = pings.iter().map(|(v, _)| v.len()).min().unwrap_or(0);
    let loop_max = loops
        .iter()
        .map(|(s, _)| s.latency_max_us)
        .fold(0.0, f64::max);
    let pp_max = pings
        .iter()
        .filter_map(|(v, _)| v.last().copied())
        .fold(0.0, f64::max);
    Ok(vec![
        figure(
            "loop_p50_us",
            l50,
            "us",
            &format!(
                "lockstep sim-node <-> controller-node (zero policy) over Zenoh TCP loopback, measurement published -> control received; median of {samples} steps after {warm} warm-up steps, least of {rounds} rounds [{}]; {missing} missing",
                list(&l50s)
            ),
        ),
        figure(
            "loop_p99_us",
            l99,
            "us",
            &format!(
                "same, 99th percentile, least of {rounds} rounds [{}]; max {loop_max:.1} us",
                list(&l99s)
            ),
        ),
        figure(
            "zenoh_pingpong_p50_us",
            pp50,
            "us",
            &format!(
                "raw Zenoh ping-pong, same sessions and payloads (Measurement {} B / Control {} B, no timing attachment), answered by put().wait() in the subscriber callback; median of {pp_samples}, least of {rounds} rounds [{}]; {lost} lost",
                measurement_bytes(n as u64, 0.1).len(),
                v1::Control {
                    episode: 1,
                    step: n as u64,
                    lambda: vec![0.0],
                    controller: BENCH_CONTROLLER.into()
                }
                .encoded_len(),
                list(&p50s)
            ),
        ),
        figure(
            "zenoh_pingpong_p99_us",
            pp99,
            "us",
            &format!(
                "same, 99th percentile, least of {rounds} rounds [{}]; max {pp_max:.1} us",
                list(&p99s)
            ),
        ),
        figure(
            "loop_over_pingpong_p50",
            l50 / pp50,
            "ratio",
            "loop_p50_us / zenoh_pingpong_p50_us; goal <= 1.5",
        ),
        figure(
            "loop_over_pingpong_p99",
            l99 / pp99,
            "ratio",
            "loop_p99_us / zenoh_pingpong_p99_us; goal <= 3",
        ),
    ])
}
