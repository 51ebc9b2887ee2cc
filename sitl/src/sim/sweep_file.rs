//! A sweep split across machines: the shard a process runs, the file it
//! writes, and the merge of those files back into the one sweep.
//!
//! A run's perturbation and noise depend only on its index and the
//! scenario's seed, so shard `I/N` (the indices `i` with `i mod N = I`) gives
//! exactly the runs the whole sweep would, and the merge is the unsharded
//! sweep, run for run.

use super::sweep::SweepRun;
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// Shard `index` of `count`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Shard {
    pub index: u64,
    pub count: u64,
}

impl Default for Shard {
    fn default() -> Self {
        Shard { index: 0, count: 1 }
    }
}

impl Shard {
    /// The run indices of this shard among `runs`.
    pub fn runs(self, runs: u64) -> impl Iterator<Item = u64> {
        (self.index..runs).step_by(self.count as usize)
    }

    /// How many runs this shard has among `runs`.
    pub fn len(self, runs: u64) -> u64 {
        runs.saturating_sub(self.index).div_ceil(self.count)
    }

    pub fn is_empty(self, runs: u64) -> bool {
        self.len(runs) == 0
    }
}

impl fmt::Display for Shard {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ShardError {
    #[error("{0:?}: expected I/N, e.g. 0/4 (shard I of N, counted from 0)")]
    Form(String),
    #[error("{0:?}: N must be at least 1 and I below N")]
    Range(String),
}

impl FromStr for Shard {
    type Err = ShardError;
    fn from_str(s: &str) -> Result<Self, ShardError> {
        let (i, n) = s
            .split_once('/')
            .ok_or_else(|| ShardError::Form(s.into()))?;
        let num = |x: &str| {
            x.trim()
                .parse::<u64>()
                .map_err(|_| ShardError::Form(s.into()))
        };
        let (index, count) = (num(i)?, num(n)?);
        if count == 0 || index >= count {
            return Err(ShardError::Range(s.into()));
        }
        Ok(Shard { index, count })
    }
}

/// What a sweep was asked to do: shards merge only when all of it but the
/// shard agrees.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SweepHeader {
    /// The scenario file as given on the command line (for the reader;
    /// the merge goes by `inputs_fnv1a`).
    pub scenario: String,
    /// FNV-1a of everything the runs depend on as loaded (the scenario's
    /// file, vehicle, gains, trajectory, events, seed; not the paths), so
    /// that shards from different inputs are told apart under the same
    /// file name, and the same inputs merge under another.
    pub inputs_fnv1a: String,
    pub runs: u64,
    pub spread: f64,
    pub orientation: String,
    pub no_dob: bool,
    pub thrust_errors: bool,
    /// The mixer's desaturation.
    pub mixer: String,
    pub shard: Shard,
}

/// sweep.json.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SweepFile {
    pub sweep: SweepHeader,
    pub runs: Vec<SweepRun>,
}

/// 64-bit FNV-1a, as hex.
pub fn fnv1a(bytes: &[u8]) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in bytes {
        h ^= u64::from(*b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    format!("{h:016x}")
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum MergeError {
    #[error("no sweep files to merge")]
    Empty,
    #[error("{file}: {what}")]
    Header { file: String, what: String },
    #[error("{file}: {field} is {found}, but {first} has {expected}")]
    Mismatch {
        file: String,
        first: String,
        field: &'static str,
        found: String,
        expected: String,
    },
    #[error("{file}: shard {shard} again (also in {other})")]
    Duplicate {
        file: String,
        other: String,
        shard: Shard,
    },
    #[error("shard(s) {missing} of {count} missing")]
    Missing { missing: String, count: u64 },
    #[error("{file}: shard {shard} should hold {expected}, holds {found}")]
    Runs {
        file: String,
        shard: Shard,
        expected: String,
        found: String,
    },
}

/// Merge the shards `(file name, contents)` into the whole sweep.
pub fn merge(files: Vec<(String, SweepFile)>) -> Result<SweepFile, MergeError> {
    let (first_name, first) = files.first().ok_or(MergeError::Empty)?;
    for (name, f) in &files {
        check_shape(name, &f.sweep)?;
    }
    let h0 = first.sweep.clone();
    let count = h0.shard.count;
    let mut seen: Vec<Option<&str>> = vec![None; count as usize];
    for (name, f) in &files {
        check_header(name, &f.sweep, first_name, &h0)?;
        let s = f.sweep.shard;
        if let Some(other) = seen[s.index as usize] {
            return Err(MergeError::Duplicate {
                file: name.clone(),
                other: other.into(),
                shard: s,
            });
        }
        seen[s.index as usize] = Some(name);
        let expected: Vec<u64> = s.runs(h0.runs).collect();
        let found: Vec<u64> = f.runs.iter().map(|r| r.run).collect();
        if found != expected {
            return Err(MergeError::Runs {
                file: name.clone(),
                shard: s,
                expected: summary(&expected),
                found: summary(&found),
            });
        }
    }
    let missing: Vec<String> = (0..count)
        .filter(|i| seen[*i as usize].is_none())
        .map(|i| i.to_string())
        .collect();
    if !missing.is_empty() {
        return Err(MergeError::Missing {
            missing: missing.join(", "),
            count,
        });
    }
    let mut runs: Vec<SweepRun> = files.into_iter().flat_map(|(_, f)| f.runs).collect();
    runs.sort_by_key(|r| r.run);
    Ok(SweepFile {
        sweep: SweepHeader {
            shard: Shard::default(),
            ..h0
        },
        runs,
    })
}

/// What no sweep writes: a shard outside its count, more runs than a sweep
/// takes (the merge allocates by them).
fn check_shape(name: &str, h: &SweepHeader) -> Result<(), MergeError> {
    let bad = |what: String| {
        Err(MergeError::Header {
            file: name.into(),
            what,
        })
    };
    let s = h.shard;
    if s.count == 0 || s.index >= s.count {
        return bad(format!("shard {s}: N must be at least 1 and I below N"));
    }
    if h.runs == 0 || h.runs > 100_000 || s.count > h.runs {
        return bad(format!(
            "{} runs in {} shards: runs must lie in [1, 100000] and be at least the shards",
            h.runs, s.count
        ));
    }
    Ok(())
}

fn check_header(
    name: &str,
    h: &SweepHeader,
    first_name: &str,
    h0: &SweepHeader,
) -> Result<(), MergeError> {
    // Not the scenario's path: the same inputs may sit elsewhere on
    // another machine (the hash below tells inputs apart).
    let fields: [(&'static str, String, String); 7] = [
        (
            "inputs_fnv1a",
            h.inputs_fnv1a.clone(),
            h0.inputs_fnv1a.clone(),
        ),
        ("runs", h.runs.to_string(), h0.runs.to_string()),
        ("spread", h.spread.to_string(), h0.spread.to_string()),
        ("orientation", h.orientation.clone(), h0.orientation.clone()),
        ("mixer", h.mixer.clone(), h0.mixer.clone()),
        (
            "no_dob / thrust_errors",
            format!("{} / {}", h.no_dob, h.thrust_errors),
            format!("{} / {}", h0.no_dob, h0.thrust_errors),
        ),
        (
            "the shard count",
            h.shard.count.to_string(),
            h0.shard.count.to_string(),
        ),
    ];
    for (field, found, expected) in fields {
        if found != expected {
            return Err(MergeError::Mismatch {
                file: name.into(),
                first: first_name.into(),
                field,
                found,
                expected,
            });
        }
    }
    Ok(())
}

/// Run indices, shortened for a message.
fn summary(v: &[u64]) -> String {
    match v {
        [] => "none".into(),
        [a] => format!("run {a}"),
        _ if v.len() <= 6 => format!("runs {v:?}"),
        _ => format!(
            "{} runs ({}, {}, … {})",
            v.len(),
            v[0],
            v[1],
            v[v.len() - 1]
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_partition_the_runs() {
        for runs in [0u64, 1, 7, 100] {
            for count in 1..6u64 {
                let mut all: Vec<u64> = (0..count)
                    .flat_map(|index| Shard { index, count }.runs(runs))
                    .collect();
                for index in 0..count {
                    let s = Shard { index, count };
                    assert_eq!(s.len(runs), s.runs(runs).count() as u64, "{s} of {runs}");
                }
                all.sort();
                assert_eq!(all, (0..runs).collect::<Vec<_>>(), "{runs} runs in {count}");
            }
        }
    }

    #[test]
    fn shard_text_is_checked() {
        assert_eq!("2/5".parse(), Ok(Shard { index: 2, count: 5 }));
        assert_eq!("5/5".parse::<Shard>(), Err(ShardError::Range("5/5".into())));
        assert_eq!("0/0".parse::<Shard>(), Err(ShardError::Range("0/0".into())));
        assert_eq!("3".parse::<Shard>(), Err(ShardError::Form("3".into())));
        assert_eq!("a/2".parse::<Shard>(), Err(ShardError::Form("a/2".into())));
        assert_eq!(
            "-1/2".parse::<Shard>(),
            Err(ShardError::Form("-1/2".into()))
        );
    }

    #[test]
    fn fnv1a_matches_its_reference_values() {
        assert_eq!(fnv1a(b""), "cbf29ce484222325");
        assert_eq!(fnv1a(b"a"), "af63dc4c8601ec8c");
    }
}
