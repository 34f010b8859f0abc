//! [`BatchServer`]: one thread that steps the transformer for many episodes at once. Episodes
//! served by one process (e.g. `qloop control --runs 100 --policy transformer`) hand their
//! [`FastState`] to the server with the step's input; the server takes every job waiting and
//! runs them as one [`FastNet::step_batch`] (each weight read once per four episodes), then
//! hands the states back. No job waits for others to arrive: a lone job runs alone, so the
//! batching costs a thread hand-over and gains when many runs step at the same time.

use crate::error::{LearningError, Result};
use crate::transformer::fast::{BatchScratch, FastNet, FastState, StepInput};
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};

/// Most jobs stepped together.
const MAX_BATCH: usize = 64;

/// One episode's step: its state, the step's input, and where to return the state.
struct Job {
    state: Box<FastState>,
    input: StepInput,
    reply: SyncSender<(Box<FastState>, Result<()>)>,
}

/// A thread stepping one network for many episodes (see the module documentation). Dropping
/// the last handle stops the thread.
#[derive(Clone, Debug)]
pub struct BatchServer {
    net: FastNet,
    /// Jobs, boxed so that the channel moves a pointer.
    jobs: SyncSender<Box<Job>>,
}

impl BatchServer {
    /// Starts the thread for `net`.
    pub fn start(net: FastNet) -> Result<Self> {
        let (jobs, rx) = sync_channel::<Box<Job>>(4 * MAX_BATCH);
        let worker = net.clone();
        std::thread::Builder::new()
            .name("transformer-batch".into())
            .spawn(move || serve(&worker, &rx))
            .map_err(|e| LearningError::Config(format!("cannot start the batch thread: {e}")))?;
        Ok(Self { net, jobs })
    }

    /// The network.
    pub fn net(&self) -> &FastNet {
        &self.net
    }

    /// Steps `state` with `input` on the server thread (together with whatever other
    /// episodes are waiting) and returns it; the logits are in the returned state.
    pub fn step(&self, state: Box<FastState>, input: StepInput) -> Result<Box<FastState>> {
        let (reply, back) = sync_channel(1);
        self.jobs
            .send(Box::new(Job {
                state,
                input,
                reply,
            }))
            .map_err(|_| LearningError::Config("the batch thread has stopped".into()))?;
        let (state, result) = back
            .recv()
            .map_err(|_| LearningError::Config("the batch thread has stopped".into()))?;
        result.map(|()| state)
    }
}

/// The server loop: block for one job, take every other job already waiting, step them all.
fn serve(net: &FastNet, rx: &Receiver<Box<Job>>) {
    let mut scratch = BatchScratch::default();
    let mut batch: Vec<Box<Job>> = Vec::with_capacity(MAX_BATCH);
    while let Ok(first) = rx.recv() {
        batch.push(first);
        while batch.len() < MAX_BATCH {
            match rx.try_recv() {
                Ok(job) => batch.push(job),
                Err(_) => break,
            }
        }
        let inputs: Vec<StepInput> = batch.iter().map(|j| j.input).collect();
        let result = {
            let mut states: Vec<&mut FastState> = batch.iter_mut().map(|j| &mut *j.state).collect();
            net.step_batch(&mut states, &inputs, &mut scratch)
        };
        match result {
            Ok(()) => {
                for job in batch.drain(..) {
                    let Job { state, reply, .. } = *job;
                    let _ = reply.send((state, Ok(())));
                }
            }
            Err(_) => {
                // One bad input refuses the whole batch before any state changes: step each
                // alone so that only the bad one fails.
                for job in batch.drain(..) {
                    let Job {
                        mut state,
                        input,
                        reply,
                    } = *job;
                    let r = net.step_input(&mut state, &input).map(|_| ());
                    let _ = reply.send((state, r));
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::DTYPE;
    use crate::transformer::PolicyNet;
    use crate::{ModelConfig, TransformerPolicy};
    use candle_core::Device;
    use candle_nn::{VarBuilder, VarMap};
    use physics::models::{ModelSpec, QubitParams};
    use physics::{EpisodeSpec, Scheme, State, StateData, TargetSpec};
    use policies::episode::run_episode;

    fn spec(episode: u64) -> EpisodeSpec {
        EpisodeSpec {
            model: ModelSpec::Qubit(QubitParams::default()),
            scheme: Scheme::Rouchon,
            dt: 0.03,
            steps: 40,
            seed: 3,
            episode,
            initial: StateData::from_state(&State::from_bloch([0.3, 0.1, 0.5]).unwrap()),
            target: TargetSpec::Bloch([0.0, 1.0, 0.0]),
            lambda_min: -4.0,
            lambda_max: 4.0,
            initial_control: 0.0,
            delay_steps: 0,
            detector_bandwidth: 0.0,
            more_controls: Vec::new(),
            target_follows_drift: false,
        }
    }

    /// Eight episodes run at once on eight threads through one server give, bit for bit, the
    /// controls of the same episodes run alone without it; on one record channel and control,
    /// and on two of each (a model file's).
    #[test]
    fn episodes_through_one_server_equal_episodes_alone() {
        let one = ModelConfig {
            context: 40,
            ..ModelConfig::tiny()
        };
        same_through_the_server(&one, &spec);
        let data = crate::data::dataset::tests::two_channel_config();
        let two = ModelConfig {
            channels: 2,
            more_bins: data.more_bins.clone(),
            ..one
        };
        let spec_two = |e: u64| {
            let spec = data.spec(e, data.initial_bloch(e)).unwrap();
            assert_eq!((spec.model.channels(), spec.controls()), (2, 2));
            spec
        };
        same_through_the_server(&two, &spec_two);
    }

    /// Eight episodes of `spec` run by random-weight networks of `cfg`, alone and through one
    /// server from eight threads: the same controls bit for bit.
    fn same_through_the_server(cfg: &ModelConfig, spec: &(dyn Fn(u64) -> EpisodeSpec + Sync)) {
        let cfg = cfg.clone();
        let vm = VarMap::new();
        PolicyNet::new(&cfg, VarBuilder::from_varmap(&vm, DTYPE, &Device::Cpu)).unwrap();
        let net = FastNet::from_varmap(&cfg, &vm).unwrap();
        let server = BatchServer::start(net.clone()).unwrap();
        let alone: Vec<Vec<f64>> = (0..8)
            .map(|e| {
                let mut p = TransformerPolicy::new(net.clone());
                run_episode(&spec(e), &mut p).unwrap().controls
            })
            .collect();
        let together: Vec<Vec<f64>> = std::thread::scope(|scope| {
            let handles: Vec<_> = (0..8)
                .map(|e| {
                    let mut p = TransformerPolicy::new(net.clone()).with_server(server.clone());
                    scope.spawn(move || run_episode(&spec(e), &mut p).unwrap().controls)
                })
                .collect();
            handles.into_iter().map(|h| h.join().unwrap()).collect()
        });
        for (a, b) in alone.iter().zip(&together) {
            let (a, b): (Vec<u64>, Vec<u64>) = (
                a.iter().map(|v| v.to_bits()).collect(),
                b.iter().map(|v| v.to_bits()).collect(),
            );
            assert_eq!(a, b);
        }
    }
}
