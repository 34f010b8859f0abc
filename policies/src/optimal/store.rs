//! Solved tables on disk, so that a restarted controller (or `qloop replay`, `eval`) reads
//! its table instead of solving it again. One file per setup under the cache folder:
//! `$QLOOP_CACHE_DIR`, else `$XDG_CACHE_HOME/qloop`, else `$HOME/.cache/qloop`, in `optimal/`;
//! `QLOOP_CACHE_DIR=off` turns the store off.
//!
//! A file is the setup's key as one JSON line, then the grid size, the number of steps and
//! every value as little-endian `f64` (the exact numbers, so a read table gives the same
//! controls as a solved one, bit for bit), then an FNV-1a checksum of everything before it. A
//! file whose key, size or checksum does not match is ignored (and replaced); it is written to a
//! temporary name and renamed, so a killed writer leaves no partial table under the real name.

use super::bellman::Solution;
use super::grid::BlochGrid;
use physics::hash::fnv1a;
use std::path::{Path, PathBuf};

/// The folder of the stored tables (`None`: the store is off or no folder is known).
pub fn folder() -> Option<PathBuf> {
    let base = match std::env::var_os("QLOOP_CACHE_DIR") {
        Some(v) if v == "off" => return None,
        Some(v) => PathBuf::from(v),
        None => match std::env::var_os("XDG_CACHE_HOME") {
            Some(v) => PathBuf::from(v).join("qloop"),
            None => PathBuf::from(std::env::var_os("HOME")?).join(".cache/qloop"),
        },
    };
    Some(base.join("optimal"))
}

/// The file of the setup whose key is `key` (JSON) in `dir`.
pub fn path(dir: &Path, key: &str) -> PathBuf {
    dir.join(format!("{:016x}.table", fnv1a(key.as_bytes())))
}

/// The bytes of `solution` under `key`.
fn encode(key: &str, solution: &Solution) -> Vec<u8> {
    let n = solution.grid.points() as u64;
    let steps = solution.values.len() as u64;
    let mut out = Vec::with_capacity(key.len() + 24 + 8 * solution.grid.len() * steps as usize);
    out.extend_from_slice(key.as_bytes());
    out.push(b'\n');
    out.extend_from_slice(&n.to_le_bytes());
    out.extend_from_slice(&steps.to_le_bytes());
    for v in solution.values.iter().flatten() {
        out.extend_from_slice(&v.to_le_bytes());
    }
    let sum = fnv1a(&out);
    out.extend_from_slice(&sum.to_le_bytes());
    out
}

/// The solution stored in `bytes` under `key`, if the bytes are one, whole and intact.
fn decode(key: &str, bytes: &[u8]) -> Option<Solution> {
    let (body, sum) = bytes.split_at_checked(bytes.len().checked_sub(8)?)?;
    if fnv1a(body) != u64::from_le_bytes(sum.try_into().ok()?) {
        return None;
    }
    let rest = body.strip_prefix(key.as_bytes())?.strip_prefix(b"\n")?;
    let (n, rest) = rest.split_at_checked(8)?;
    let (steps, rest) = rest.split_at_checked(8)?;
    let n = usize::try_from(u64::from_le_bytes(n.try_into().ok()?)).ok()?;
    let steps = usize::try_from(u64::from_le_bytes(steps.try_into().ok()?)).ok()?;
    let grid = BlochGrid::new(n);
    if grid.points() != n || rest.len() != 8 * grid.len().checked_mul(steps)? {
        return None;
    }
    let values = rest
        .chunks_exact(8 * grid.len())
        .map(|step| {
            step.chunks_exact(8)
                .map(|b| f64::from_le_bytes(b.try_into().expect("chunks of 8")))
                .collect()
        })
        .collect();
    Some(Solution { grid, values })
}

/// The table stored for `key` in `dir`, if there is an intact one.
pub fn load(dir: &Path, key: &str) -> Option<Solution> {
    let file = path(dir, key);
    let bytes = std::fs::read(&file).ok()?;
    let solution = decode(key, &bytes);
    if solution.is_none() {
        tracing::warn!(file = %file.display(), "ignoring a damaged or foreign optimal-policy table");
    }
    solution
}

/// Stores `solution` for `key` in `dir` (failures are logged, not fatal: the table is
/// still in memory).
pub fn save(dir: &Path, key: &str, solution: &Solution) {
    let file = path(dir, key);
    let tmp = file.with_extension(format!("tmp{}", std::process::id()));
    let result = std::fs::create_dir_all(dir)
        .and_then(|()| std::fs::write(&tmp, encode(key, solution)))
        .and_then(|()| std::fs::rename(&tmp, &file));
    if let Err(e) = result {
        std::fs::remove_file(&tmp).ok();
        tracing::warn!(file = %file.display(), error = %e, "cannot store the optimal-policy table");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_stored_table_reads_back_exactly_and_damage_or_another_key_is_refused() {
        let dir = std::env::temp_dir().join(format!("qloop-store-{}", std::process::id()));
        let solution = Solution {
            grid: BlochGrid::new(3),
            values: (0..4)
                .map(|k| {
                    (0..27)
                        .map(|i| (k * 27 + i) as f64 / 7.0 - 1.0e-300)
                        .collect()
                })
                .collect(),
        };
        save(&dir, "key-a", &solution);
        let back = load(&dir, "key-a").unwrap();
        assert_eq!(back.grid, solution.grid);
        let bits =
            |s: &Solution| -> Vec<u64> { s.values.iter().flatten().map(|v| v.to_bits()).collect() };
        assert_eq!(bits(&back), bits(&solution));
        assert!(load(&dir, "key-b").is_none());
        // Another key that hashed to the same file is refused by the key line.
        std::fs::copy(path(&dir, "key-a"), path(&dir, "key-c")).unwrap();
        assert!(load(&dir, "key-c").is_none());
        // A flipped byte, a truncated file and garbage are refused.
        let file = path(&dir, "key-a");
        let mut bytes = std::fs::read(&file).unwrap();
        bytes[40] ^= 1;
        std::fs::write(&file, &bytes).unwrap();
        assert!(load(&dir, "key-a").is_none());
        std::fs::write(&file, &encode("key-a", &solution)[..100]).unwrap();
        assert!(load(&dir, "key-a").is_none());
        std::fs::write(&file, b"not a table").unwrap();
        assert!(load(&dir, "key-a").is_none());
        std::fs::remove_dir_all(&dir).ok();
    }
}
