//! What this machine allows a command: worker threads, concurrent runs, and memory (checked
//! against the estimates of [`crate::footprint`] before anything large is allocated).

use anyhow::{Result, bail};

/// Worker threads allowed per core: `--threads` is at most this many times the cores
/// (beyond that a thread only adds start-up time and memory; results never depend on it).
pub const THREADS_PER_CORE: usize = 4;

/// The most runs one `qloop sim` or `qloop control` serves (`--runs`): each run is a thread
/// of its own with its own Zenoh declarations; the load test serves 100, and 1024 threads
/// stay far below the kernel's limits on threads and memory maps per process.
pub const MAX_RUNS: usize = 1024;

/// The memory assumed available where `/proc/meminfo` cannot be read (not Linux): 4 GiB.
pub const FALLBACK_MEMORY: u64 = 4 << 30;

/// The cores of this machine (1 where that cannot be told).
pub fn cores() -> usize {
    std::thread::available_parallelism().map_or(1, usize::from)
}

/// The most worker threads `--threads` may ask for: [`THREADS_PER_CORE`] x [`cores`].
pub fn max_threads() -> usize {
    THREADS_PER_CORE * cores()
}

/// Checks a `--threads` value (0: all cores) against [`max_threads`]; returns the number of
/// threads that will run.
pub fn threads(flag: &str, n: usize) -> Result<usize> {
    let max = max_threads();
    if n > max {
        bail!(
            "invalid value {n} for --{flag}: at most {max} ({THREADS_PER_CORE} x the {} cores of this machine; 0 uses every core, and results do not depend on the thread count)",
            cores()
        );
    }
    Ok(if n == 0 { cores() } else { n })
}

/// Checks a `--runs` value: `1..=`[`MAX_RUNS`].
pub fn runs(n: usize) -> Result<()> {
    crate::flags::count(
        "runs",
        n as u64,
        1,
        MAX_RUNS as u64,
        "each run is a thread of its own with its own Zenoh subscriptions",
    )
}

/// The memory a command may use and where that figure comes from.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Memory {
    /// Bytes available.
    pub bytes: u64,
    /// Where the figure comes from, for messages.
    pub source: &'static str,
}

/// `MemAvailable` of `/proc/meminfo`, or [`FALLBACK_MEMORY`] where that cannot be read.
pub fn available_memory() -> Memory {
    match std::fs::read_to_string("/proc/meminfo")
        .ok()
        .as_deref()
        .and_then(mem_available)
    {
        Some(bytes) => Memory {
            bytes,
            source: "MemAvailable in /proc/meminfo",
        },
        None => Memory {
            bytes: FALLBACK_MEMORY,
            source: "no MemAvailable in /proc/meminfo here: a fixed cap",
        },
    }
}

/// The `MemAvailable:  N kB` line of a `/proc/meminfo` text, in bytes.
fn mem_available(meminfo: &str) -> Option<u64> {
    let line = meminfo
        .lines()
        .find_map(|l| l.strip_prefix("MemAvailable:"))?;
    let kb: u64 = line.trim().strip_suffix("kB")?.trim().parse().ok()?;
    kb.checked_mul(1024)
}

/// A byte count for messages: `789 B`, `45.6 MiB`, `12.3 GiB`, `4.5 TiB`, `2.12e6 TiB`.
pub fn human(bytes: u128) -> String {
    const MIB: f64 = (1u64 << 20) as f64;
    const GIB: f64 = (1u64 << 30) as f64;
    const TIB: f64 = (1u64 << 40) as f64;
    let b = bytes as f64;
    if b >= 1e4 * TIB {
        format!("{:.2e} TiB", b / TIB)
    } else if b >= TIB {
        format!("{:.1} TiB", b / TIB)
    } else if b >= GIB {
        format!("{:.1} GiB", b / GIB)
    } else if b >= MIB {
        format!("{:.1} MiB", b / MIB)
    } else {
        format!("{bytes} B")
    }
}

/// Refuses a command whose estimated `need` (bytes, for `what`) exceeds `available`; the
/// message says which flags to lower.
pub fn check_memory_against(need: u128, available: &Memory, what: &str, lower: &str) -> Result<()> {
    if need > u128::from(available.bytes) {
        bail!(
            "{what} needs about {} of memory, more than the {} available ({}); lower {lower}",
            human(need),
            human(u128::from(available.bytes)),
            available.source
        );
    }
    Ok(())
}

/// [`check_memory_against`] this machine's [`available_memory`].
pub fn check_memory(need: u128, what: &str, lower: &str) -> Result<()> {
    check_memory_against(need, &available_memory(), what, lower)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mem_available_reads_the_kernel_line() {
        let text = "MemTotal:       24000000 kB\nMemFree:         5000000 kB\nMemAvailable:   22000000 kB\n";
        assert_eq!(mem_available(text), Some(22_000_000 * 1024));
        assert_eq!(mem_available("MemTotal: 1 kB\n"), None);
        assert_eq!(mem_available("MemAvailable: lots\n"), None);
        assert!(available_memory().bytes > 0);
    }

    #[test]
    fn memory_beyond_the_available_is_refused_with_the_flags_to_lower() {
        let m = Memory {
            bytes: 1 << 30,
            source: "test",
        };
        assert!(check_memory_against(1 << 29, &m, "x", "--traj").is_ok());
        let e = check_memory_against(3 << 30, &m, "qloop ensemble", "--traj or --steps")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("3.0 GiB") && e.contains("1.0 GiB") && e.contains("--traj"),
            "{e}"
        );
        assert_eq!(human(512), "512 B");
        assert_eq!(human(3 << 20), "3.0 MiB");
        assert_eq!(human(5 << 40), "5.0 TiB");
        assert_eq!(human(1 << 80), "1.10e12 TiB");
    }

    #[test]
    fn thread_and_run_counts_are_bounded() {
        assert_eq!(threads("threads", 0).unwrap(), cores());
        assert_eq!(threads("threads", max_threads()).unwrap(), max_threads());
        let e = threads("threads", max_threads() + 1)
            .unwrap_err()
            .to_string();
        assert!(e.contains("--threads") && e.contains("cores"), "{e}");
        assert!(runs(1).is_ok() && runs(MAX_RUNS).is_ok());
        assert!(runs(0).is_err());
        assert!(
            runs(MAX_RUNS + 1)
                .unwrap_err()
                .to_string()
                .contains("thread")
        );
    }
}
