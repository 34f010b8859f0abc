//! Numeric flags: the clap value parsers every number on the command line goes through, and
//! the range checks run on the merged options (flags over `--config` file), each naming the
//! flag, the value and what is allowed.

use anyhow::{Result, bail};
use std::time::Duration;

/// Parses a float flag and refuses NaN and the infinities (clap names the flag and value).
pub fn finite(s: &str) -> Result<f64, String> {
    let v: f64 = s
        .parse()
        .map_err(|_| "not a number (expected e.g. 0.5 or -2e-3)".to_string())?;
    if v.is_finite() {
        Ok(v)
    } else {
        Err("must be a finite number (NaN and infinities are refused)".into())
    }
}

/// An unsigned integer type a count flag can hold.
pub trait Whole: Sized {
    /// The largest value of the type.
    const MAX: u128;
    /// The value `v`, which is at most [`Whole::MAX`].
    fn from_u128(v: u128) -> Self;
}

impl Whole for u64 {
    const MAX: u128 = u64::MAX as u128;
    fn from_u128(v: u128) -> Self {
        v as u64
    }
}

impl Whole for usize {
    const MAX: u128 = usize::MAX as u128;
    fn from_u128(v: u128) -> Self {
        v as usize
    }
}

/// Parses an integer flag written in digits; `1e12`, `2.5`, `-3` and values beyond the type
/// are refused with a message that says why (clap names the flag and the value).
pub fn whole<T: Whole>(s: &str) -> Result<T, String> {
    if !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit()) {
        return match s.parse::<u128>() {
            Ok(v) if v <= T::MAX => Ok(T::from_u128(v)),
            _ => Err(format!("too large: at most {}", T::MAX)),
        };
    }
    Err(match s.parse::<f64>() {
        Ok(v) if v < 0.0 => "must not be negative".to_string(),
        Ok(v) if v.is_finite() && v.fract() == 0.0 && (v as u128) <= T::MAX => {
            format!("integer flags take digits only: write {v:.0} for {s}")
        }
        Ok(v) if v.is_finite() && v.fract() == 0.0 => format!("too large: at most {}", T::MAX),
        _ => "not a whole number (digits only, e.g. 1000)".to_string(),
    })
}

/// A float for messages: plain (`0.5`, `-3`) or, when very large or small, `1e300`.
pub fn show(v: f64) -> String {
    let a = v.abs();
    if a != 0.0 && a.is_finite() && !(1e-4..1e15).contains(&a) {
        format!("{v:e}")
    } else {
        format!("{v}")
    }
}

/// Refuses `value` of `--flag` unless it is finite and `ok`; `allowed` says what is.
pub fn float(flag: &str, value: f64, ok: bool, allowed: &str) -> Result<()> {
    if value.is_finite() && ok {
        Ok(())
    } else {
        bail!("invalid value {} for --{flag}: {allowed}", show(value))
    }
}

/// Refuses `value` of `--flag` unless it is a finite number `> 0`.
pub fn positive(flag: &str, value: f64) -> Result<()> {
    float(flag, value, value > 0.0, "must be a finite number > 0")
}

/// Refuses `value` of `--flag` unless it is a finite number `>= 0`.
pub fn non_negative(flag: &str, value: f64) -> Result<()> {
    float(flag, value, value >= 0.0, "must be a finite number >= 0")
}

/// Refuses `value` of `--flag` below `min`.
pub fn at_least(flag: &str, value: u64, min: u64) -> Result<()> {
    count(flag, value, min, u64::MAX, "")
}

/// Refuses `value` of `--flag` outside `min..=max`; `why` explains the upper bound.
pub fn count(flag: &str, value: u64, min: u64, max: u64, why: &str) -> Result<()> {
    if value < min {
        bail!("invalid value {value} for --{flag}: must be at least {min}");
    }
    if value > max {
        bail!("invalid value {value} for --{flag}: at most {max} ({why})");
    }
    Ok(())
}

/// The longest duration a flag may give, in seconds (about 31.7 years): deadlines are
/// `now + duration`, which overflows the clock for durations near [`Duration::MAX`].
pub const MAX_SECONDS: u64 = 1_000_000_000;

/// Why durations stop at [`MAX_SECONDS`].
const MAX_SECONDS_WHY: &str = "about 31.7 years; deadlines beyond overflow the clock";

/// A duration flag in seconds: finite, `> 0` (or `>= 0` with `zero_ok`), at most
/// [`MAX_SECONDS`].
pub fn seconds(flag: &str, value: f64, zero_ok: bool) -> Result<Duration> {
    let allowed = if zero_ok {
        "must be a finite number of seconds >= 0"
    } else {
        "must be a finite number of seconds > 0"
    };
    float(
        flag,
        value,
        value > 0.0 || (zero_ok && value == 0.0),
        allowed,
    )?;
    if value > MAX_SECONDS as f64 {
        bail!(
            "invalid value {} for --{flag}: at most {MAX_SECONDS} seconds ({MAX_SECONDS_WHY})",
            show(value)
        );
    }
    Ok(Duration::from_secs_f64(value))
}

/// A duration flag in whole ticks, `per_second` of them a second (1000 for milliseconds):
/// `1..=`[`MAX_SECONDS`] seconds' worth.
pub fn ticks(flag: &str, value: u64, per_second: u64) -> Result<()> {
    count(flag, value, 1, MAX_SECONDS * per_second, MAX_SECONDS_WHY)
}

/// Parses a comma-separated Bloch vector `x,y,z`.
pub fn parse_bloch(s: &str) -> Result<[f64; 3]> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    let [x, y, z] = parts.as_slice() else {
        bail!("expected a Bloch vector x,y,z, got {s:?}");
    };
    let p = |v: &str| match v.parse::<f64>() {
        Ok(x) if x.is_finite() => Ok(x),
        Ok(_) => bail!("{v:?} in {s:?} is not a finite number"),
        Err(e) => bail!("bad number {v:?} in {s:?}: {e}"),
    };
    Ok([p(x)?, p(y)?, p(z)?])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finite_refuses_nan_and_infinities() {
        assert_eq!(finite("-2.5e-1"), Ok(-0.25));
        for bad in ["nan", "NaN", "inf", "-inf", "infinity"] {
            assert!(finite(bad).unwrap_err().contains("finite"), "{bad}");
        }
        assert!(finite("abc").unwrap_err().contains("not a number"));
    }

    #[test]
    fn whole_takes_digits_and_says_why_it_refuses_the_rest() {
        assert_eq!(whole::<u64>("1000"), Ok(1000));
        assert_eq!(whole::<usize>("0"), Ok(0));
        assert!(whole::<u64>("1e12").unwrap_err().contains("1000000000000"));
        assert!(whole::<u64>("4e9").unwrap_err().contains("4000000000"));
        assert!(whole::<u64>("-3").unwrap_err().contains("negative"));
        assert!(whole::<u64>("2.5").unwrap_err().contains("whole number"));
        assert!(whole::<u64>("nan").unwrap_err().contains("whole number"));
        assert!(whole::<u64>("").unwrap_err().contains("whole number"));
        let too_big = whole::<u64>("18446744073709551616").unwrap_err();
        assert!(too_big.contains("18446744073709551615"), "{too_big}");
        assert!(whole::<u64>("1e30").unwrap_err().contains("too large"));
        assert_eq!(whole::<u64>("18446744073709551615"), Ok(u64::MAX));
    }

    #[test]
    fn show_keeps_ordinary_numbers_plain() {
        assert_eq!(show(0.5), "0.5");
        assert_eq!(show(-3.0), "-3");
        assert_eq!(show(0.0), "0");
        assert_eq!(show(1e300), "1e300");
        assert_eq!(show(f64::NAN), "NaN");
    }

    #[test]
    fn range_checks_name_the_flag_and_the_value() {
        let e = positive("dt", 0.0).unwrap_err().to_string();
        assert!(
            e.contains("--dt") && e.contains("0") && e.contains("> 0"),
            "{e}"
        );
        assert!(positive("dt", f64::NAN).is_err());
        assert!(non_negative("kappa", 0.0).is_ok());
        assert!(non_negative("kappa", -1.0).is_err());
        let e = count("runs", 5000, 1, 1024, "one thread per run")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("--runs 5000") || e.contains("5000 for --runs"),
            "{e}"
        );
        assert!(e.contains("1024") && e.contains("thread"), "{e}");
        assert!(
            count("runs", 0, 1, 1024, "")
                .unwrap_err()
                .to_string()
                .contains("at least 1")
        );
    }

    #[test]
    fn seconds_are_positive_and_fit_a_duration() {
        assert_eq!(
            seconds("idle-s", 1.5, false).unwrap(),
            Duration::from_millis(1500)
        );
        assert!(seconds("idle-s", 0.0, false).is_err());
        assert_eq!(seconds("wait-s", 0.0, true).unwrap(), Duration::ZERO);
        let e = seconds("duration-s", 1e300, false).unwrap_err().to_string();
        assert!(
            e.contains("--duration-s") && e.contains("at most 1000000000"),
            "{e}"
        );
        assert!(seconds("duration-s", 1e9, false).is_ok());
        assert!(ticks("timeout-ms", 0, 1000).is_err());
        assert!(ticks("timeout-ms", 1_000_000_000_000, 1000).is_ok());
        assert!(ticks("timeout-ms", 1_000_000_000_001, 1000).is_err());
        assert!(seconds("wait-s", -1.0, true).is_err());
    }
}
