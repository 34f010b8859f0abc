//! Stopping on a signal: Ctrl-C as a flag for commands that run until interrupted, SIGINT and
//! SIGTERM as a flag for those that finish a file when stopped, and, for nodes whose serving
//! loop cannot watch a flag, finishing their recording and exiting on either signal.

use recordings::SharedLog;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicI32, Ordering};

/// A flag set when the process receives Ctrl-C (SIGINT), watched by a background thread.
pub fn ctrl_c_flag() -> Arc<AtomicBool> {
    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    std::thread::spawn(move || {
        if let Ok(rt) = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
        {
            rt.block_on(async {
                if tokio::signal::ctrl_c().await.is_ok() {
                    flag.store(true, Ordering::SeqCst);
                }
            });
        }
    });
    stop
}

/// Set by SIGINT or SIGTERM (see [`stop_signal`]); says which arrived.
#[derive(Clone, Debug, Default)]
pub struct StopSignal {
    stop: Arc<AtomicBool>,
    signal: Arc<AtomicI32>,
}

impl StopSignal {
    /// Whether a signal arrived.
    pub fn is_set(&self) -> bool {
        self.stop.load(Ordering::SeqCst)
    }

    /// The flag itself, for loops that take an `AtomicBool`.
    pub fn flag(&self) -> &AtomicBool {
        &self.stop
    }

    /// The signal's name (`SIGINT`, `SIGTERM`), once one arrived.
    pub fn name(&self) -> Option<&'static str> {
        self.is_set()
            .then(|| signal_name(self.signal.load(Ordering::SeqCst)))
    }
}

/// A flag set on SIGINT (Ctrl-C) or SIGTERM. The handlers are installed before this returns,
/// so a signal that arrives afterwards never kills the process.
pub fn stop_signal() -> std::io::Result<StopSignal> {
    let stop = StopSignal::default();
    let flag = stop.clone();
    on_first_signal(move |signo| {
        flag.signal.store(signo, Ordering::SeqCst);
        flag.stop.store(true, Ordering::SeqCst);
    })?;
    Ok(stop)
}

/// On SIGINT or SIGTERM: finishes `log` (summary and footer; writes racing with it fail
/// harmlessly), says so on stderr and exits with status 128 + the signal number (130, 143).
/// The handlers are installed before this returns.
pub fn finish_on_signal(log: SharedLog) -> std::io::Result<()> {
    on_first_signal(move |signo| {
        let name = signal_name(signo);
        match log.finish() {
            Ok(()) => eprintln!("{name}: recording {} finished; exiting", log.path()),
            Err(e) => eprintln!("{name}: cannot finish recording {}: {e}", log.path()),
        }
        std::process::exit(128 + signo);
    })
}

fn signal_name(signo: i32) -> &'static str {
    match signo {
        libc::SIGINT => "SIGINT",
        libc::SIGTERM => "SIGTERM",
        _ => "signal",
    }
}

/// Installs handlers for SIGINT and SIGTERM now and runs `then` with the signal number on a
/// background thread when the first arrives (later ones are ignored).
#[cfg(unix)]
fn on_first_signal(then: impl FnOnce(i32) + Send + 'static) -> std::io::Result<()> {
    use tokio::signal::unix::{SignalKind, signal};
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    let (mut int, mut term) = {
        let _entered = rt.enter();
        (
            signal(SignalKind::interrupt())?,
            signal(SignalKind::terminate())?,
        )
    };
    std::thread::Builder::new()
        .name("signals".into())
        .spawn(move || {
            let signo = rt.block_on(async {
                tokio::select! {
                    _ = int.recv() => libc::SIGINT,
                    _ = term.recv() => libc::SIGTERM,
                }
            });
            // The handlers stay installed for the life of the process: a second signal is
            // ignored and cannot kill it while it finishes its file.
            then(signo);
        })?;
    Ok(())
}

/// Installs a Ctrl-C handler now (no SIGTERM off unix) and runs `then` when it fires.
#[cfg(not(unix))]
fn on_first_signal(then: impl FnOnce(i32) + Send + 'static) -> std::io::Result<()> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    std::thread::Builder::new()
        .name("signals".into())
        .spawn(move || {
            if rt.block_on(tokio::signal::ctrl_c()).is_ok() {
                then(libc::SIGINT);
            }
        })?;
    Ok(())
}
