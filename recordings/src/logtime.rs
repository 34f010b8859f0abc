//! Log times (ns since the Unix epoch) in words: a UTC date when the value is a calendar time
//! of this era, else the plain count, so that a zero or placeholder never reads as a 1970 date.

/// 2000-01-01T00:00:00Z in ns since the Unix epoch.
const ERA_START_NS: u64 = 946_684_800 * 1_000_000_000;
/// 2100-01-01T00:00:00Z in ns since the Unix epoch.
const ERA_END_NS: u64 = 4_102_444_800 * 1_000_000_000;

/// Whether `ns` is a plausible wall-clock log time (between the years 2000 and 2100).
pub fn is_calendar_time(ns: u64) -> bool {
    (ERA_START_NS..ERA_END_NS).contains(&ns)
}

/// `ns` as `2025-03-01 12:00:00.123456 UTC` when it is a calendar time, else as
/// `123 ns after the Unix epoch (not a calendar time)`.
pub fn describe_log_time(ns: u64) -> String {
    if !is_calendar_time(ns) {
        return format!("{ns} ns after the Unix epoch (not a calendar time)");
    }
    let secs = ns / 1_000_000_000;
    let micros = (ns % 1_000_000_000) / 1_000;
    let (y, m, d) = civil_from_days(secs / 86_400);
    let s = secs % 86_400;
    format!(
        "{y:04}-{m:02}-{d:02} {:02}:{:02}:{:02}.{micros:06} UTC",
        s / 3600,
        (s / 60) % 60,
        s % 60
    )
}

/// The range `[first, last]` of log times in words, with its length when both ends are
/// calendar times.
pub fn describe_log_range([first, last]: [u64; 2]) -> String {
    if is_calendar_time(first) && is_calendar_time(last) && first <= last {
        format!(
            "{} .. {} ({:.3} s)",
            describe_log_time(first),
            describe_log_time(last),
            (last - first) as f64 / 1e9
        )
    } else {
        format!(
            "{} .. {}",
            describe_log_time(first),
            describe_log_time(last)
        )
    }
}

/// Year, month and day of `days` since 1970-01-01 (proleptic Gregorian; H. Hinnant's
/// `civil_from_days` for non-negative days).
fn civil_from_days(days: u64) -> (u64, u64, u64) {
    let z = days + 719_468;
    let era = z / 146_097;
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + u64::from(m <= 2);
    (y, m, d)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn calendar_times_read_as_utc_dates() {
        // 2024-02-29T23:59:59.5Z (a leap day).
        assert_eq!(
            describe_log_time(1_709_251_199_500_000_000),
            "2024-02-29 23:59:59.500000 UTC"
        );
        assert_eq!(
            describe_log_time(ERA_START_NS),
            "2000-01-01 00:00:00.000000 UTC"
        );
        assert_eq!(
            describe_log_range([1_709_251_199_500_000_000, 1_709_251_201_000_000_000]),
            "2024-02-29 23:59:59.500000 UTC .. 2024-03-01 00:00:01.000000 UTC (1.500 s)"
        );
    }

    #[test]
    fn zero_and_placeholder_times_never_read_as_dates() {
        for ns in [0, 1_000, ERA_START_NS - 1, ERA_END_NS, u64::MAX] {
            let s = describe_log_time(ns);
            assert!(s.contains("not a calendar time"), "{ns}: {s}");
            assert!(!s.contains("1970"), "{ns}: {s}");
        }
        assert_eq!(
            describe_log_range([0, 0]),
            "0 ns after the Unix epoch (not a calendar time) .. 0 ns after the Unix epoch (not a calendar time)"
        );
    }
}
