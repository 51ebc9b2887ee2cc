//! The parameter service of component 191: PARAM_REQUEST_LIST (paced),
//! PARAM_REQUEST_READ (by name or index) and PARAM_SET, over the table in
//! [`aeromanip::params`]. An accepted set is written to the parameter file
//! (temporary file, fsync, rename, fsync of the directory) before it is
//! answered or applied, so an answered value survives any crash; the
//! control task picks the new configuration up at its next tick.

use super::control::Snapshot;
use aeromanip::config::Config;
use aeromanip::mav::dialect::*;
use aeromanip::mav::param_encoding::{self, Encoding};
use aeromanip::mav::{status_texts, MavMessage};
use aeromanip::params::{parse_file, render_file, FlightPhase, ParamTable, ParamType, Refusal};
use aeromanip::supervisor::State;
use anyhow::{Context, Result};
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Duration;
use tokio::sync::{mpsc, watch};

/// Gap between PARAM_VALUEs of a list, so a radio link keeps up.
const LIST_PACING: Duration = Duration::from_millis(2);
/// Lists sent at once (round robin); more requesters are refused.
const MAX_LISTINGS: usize = 8;
/// A requester's next list no sooner than this after its last one began:
/// a flood of requests is not a flood of answers.
const LIST_AGAIN_AFTER: Duration = Duration::from_secs(2);

/// A PARAM_REQUEST_LIST being answered: who asked, and the next index.
struct Listing {
    to: (u8, u8),
    next: usize,
}

/// Replace `path` with `bytes` so that a crash at any moment leaves either
/// the old file or the new one, never a mix.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    std::fs::create_dir_all(&dir)?;
    let pid = std::process::id().to_string();
    let tmp = dir.join(temporary_name(path, &pid).unwrap_or_else(|| format!(".file.tmp-{pid}")));
    {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
    }
    std::fs::rename(&tmp, path)?;
    std::fs::File::open(&dir)?.sync_all()
}

/// The name of `path`'s temporary file for the process `pid`.
fn temporary_name(path: &Path, pid: &str) -> Option<String> {
    let name = path.file_name()?.to_string_lossy().into_owned();
    Some(format!(".{name}.tmp-{pid}"))
}

/// Remove the temporary files that writes interrupted by a kill left
/// beside `path` (`.<name>.tmp-<pid>`), except those of a process still
/// running. Returns how many went.
pub fn remove_stale_temporaries(path: &Path) -> usize {
    let (Some(dir), Some(prefix)) = (path.parent(), temporary_name(path, "")) else {
        return 0;
    };
    let dir = if dir.as_os_str().is_empty() {
        Path::new(".")
    } else {
        dir
    };
    let Ok(entries) = std::fs::read_dir(dir) else {
        return 0;
    };
    let mut removed = 0;
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let Some(pid) = name.strip_prefix(&prefix) else {
            continue;
        };
        let alive = pid.parse::<u32>().is_ok() && Path::new("/proc").join(pid).exists();
        if alive {
            continue;
        }
        match std::fs::remove_file(e.path()) {
            Ok(()) => {
                removed += 1;
                tracing::info!(file = %e.path().display(), "removed an interrupted write's temporary file");
            }
            Err(err) => {
                tracing::warn!(file = %e.path().display(), %err, "cannot remove a stale temporary file")
            }
        }
    }
    removed
}

/// Apply a parameter file to a configuration at start (after removing
/// interrupted writes' temporary files). A missing file is no change; a
/// damaged one is an error naming the file and line.
pub fn load(cfg: &mut Config, table: &ParamTable, path: &Path) -> Result<BTreeMap<String, f32>> {
    remove_stale_temporaries(path);
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(BTreeMap::new()),
        Err(e) => return Err(e).with_context(|| format!("{}: cannot read", path.display())),
    };
    let values = parse_file(&text, table).map_err(|e| {
        anyhow::anyhow!(
            "{}:{}: parameter file refused: {} (fix or remove it; nothing was changed)",
            path.display(),
            e.line,
            e.why
        )
    })?;
    for (k, v) in &values {
        table
            .set(cfg, k, *v, None, FlightPhase::Ground)
            .map_err(|e| anyhow::anyhow!("{}: parameter file refused: {e}", path.display()))?;
    }
    Ok(values)
}

fn mav_type(t: ParamType) -> MavParamType {
    match t {
        ParamType::Real32 => MavParamType::MAV_PARAM_TYPE_REAL32,
        ParamType::Int32 => MavParamType::MAV_PARAM_TYPE_INT32,
    }
}

fn our_type(t: MavParamType) -> Result<ParamType, String> {
    match t {
        MavParamType::MAV_PARAM_TYPE_REAL32 => Ok(ParamType::Real32),
        MavParamType::MAV_PARAM_TYPE_INT32 => Ok(ParamType::Int32),
        other => Err(format!("{other:?}")),
    }
}

pub struct ParamService {
    pub table: ParamTable,
    pub cfg: Config,
    pub values: BTreeMap<String, f32>,
    pub path: PathBuf,
    pub state: watch::Receiver<Snapshot>,
    pub to_gcs: mpsc::Sender<MavMessage>,
    pub publish: watch::Sender<Config>,
}

impl ParamService {
    fn value_msg(&self, i: usize) -> MavMessage {
        let d = &self.table.defs()[i];
        let v = self.table.value(i, &self.cfg);
        let param_value = match d.ty {
            ParamType::Int32 => Encoding::of(self.cfg.daemon.profile).encode_int(v),
            ParamType::Real32 => v,
        };
        MavMessage::PARAM_VALUE(PARAM_VALUE_DATA {
            param_value,
            param_count: self.table.len() as u16,
            param_index: i as u16,
            param_id: d.id.as_str().into(),
            param_type: mav_type(d.ty),
        })
    }

    async fn say(&self, sev: MavSeverity, text: &str) {
        for m in status_texts(sev, text) {
            let _ = self.to_gcs.send(m).await;
        }
    }

    pub async fn run(
        mut self,
        mut rx: mpsc::Receiver<super::ParamRequest>,
        mut stop: watch::Receiver<bool>,
    ) {
        tracing::info!(parameters = self.table.len(), file = %self.path.display(), changed = self.values.len(), "parameters ready");
        // Lists go out between the other requests, paced, so a flood of
        // PARAM_REQUEST_LIST neither delays a PARAM_SET nor multiplies.
        let mut listings: std::collections::VecDeque<Listing> = Default::default();
        let mut pace = tokio::time::interval(LIST_PACING);
        pace.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        let mut coalesced = 0u64;
        let mut listed: std::collections::HashMap<(u8, u8), std::time::Instant> =
            Default::default();
        let mut warn = aeromanip::mav::throttle::Throttle::new(5.0);
        let epoch = std::time::Instant::now();
        loop {
            let super::ParamRequest { msg, from, done } = tokio::select! {
                Some(m) = rx.recv() => m,
                _ = pace.tick(), if !listings.is_empty() => {
                    if let Some(mut l) = listings.pop_front() {
                        let _ = self.to_gcs.send(self.value_msg(l.next)).await;
                        l.next += 1;
                        if l.next < self.table.len() {
                            listings.push_back(l);
                        }
                    }
                    continue;
                }
                _ = stop.changed() => break,
                else => break,
            };
            match msg {
                MavMessage::PARAM_REQUEST_LIST(_) => {
                    listed.retain(|_, t| t.elapsed() < LIST_AGAIN_AFTER);
                    if listed.contains_key(&from) || listings.iter().any(|l| l.to == from) {
                        // Being sent to it, or just sent: the repeat adds nothing.
                        coalesced += 1;
                        tracing::debug!(from = ?from, coalesced, "parameter list requested again while sending it");
                    } else if listings.len() >= MAX_LISTINGS {
                        if let Some(held) = warn.allow("lists", epoch.elapsed().as_secs_f64()) {
                            tracing::warn!(from = ?from, sending = listings.len(), held_back = held, "parameter list refused: too many being sent");
                        }
                    } else {
                        tracing::info!(from = ?from, count = self.table.len(), "parameter list requested");
                        listed.insert(from, std::time::Instant::now());
                        listings.push_back(Listing { to: from, next: 0 });
                    }
                }
                MavMessage::PARAM_REQUEST_READ(r) => {
                    let id = r.param_id.to_str().unwrap_or("").to_string();
                    let i = if r.param_index >= 0 {
                        Some(r.param_index as usize).filter(|i| *i < self.table.len())
                    } else {
                        self.table.find(&id)
                    };
                    match i {
                        Some(i) => {
                            let _ = self.to_gcs.send(self.value_msg(i)).await;
                        }
                        None => {
                            // The protocol has no error reply; say why instead.
                            let what = if r.param_index >= 0 {
                                format!("index {}", r.param_index)
                            } else {
                                id
                            };
                            self.say(
                                MavSeverity::MAV_SEVERITY_INFO,
                                &format!("no parameter {what}"),
                            )
                            .await;
                        }
                    }
                }
                MavMessage::PARAM_SET(s) => {
                    let ok = self.set(&s, from).await;
                    if let Some(d) = done {
                        let _ = d.send(ok);
                    }
                }
                _ => {}
            }
        }
    }

    /// Whether the set was accepted and saved.
    async fn set(&mut self, s: &PARAM_SET_DATA, from: (u8, u8)) -> bool {
        let id = s.param_id.to_str().unwrap_or("").to_string();
        let Some(i) = self.table.find(&id) else {
            if s.target_component == aeromanip::mav::COMPANION_COMPONENT {
                self.say(
                    MavSeverity::MAV_SEVERITY_INFO,
                    &format!("no parameter {id}"),
                )
                .await;
            }
            return false;
        };
        let mut ok = false;
        let snap = *self.state.borrow();
        let phase = match snap.state {
            State::Idle if snap.on_ground() => FlightPhase::Ground,
            State::Idle => FlightPhase::Airborne,
            State::Tracking | State::Holding => FlightPhase::Tracking,
            _ => FlightPhase::Airborne,
        };
        let mut trial = self.cfg.clone();
        let result = match our_type(s.param_type) {
            Err(got) => Err(Refusal::WrongType {
                id: id.clone(),
                expected: self.table.defs()[i].ty.name(),
                got,
            }),
            Ok(t) => {
                // Either encoding of an integer is read.
                let v = param_encoding::decode(s.param_value, s.param_type);
                self.table.set(&mut trial, &id, v, Some(t), phase)
            }
        };
        match result {
            Err(why) => {
                tracing::warn!(from = ?from, %why, "PARAM_SET refused");
                self.say(MavSeverity::MAV_SEVERITY_WARNING, &why.to_string())
                    .await;
            }
            Ok(_) => {
                let mut values = self.values.clone();
                values.insert(id.clone(), self.table.value(i, &trial));
                let text = render_file(&values);
                let path = self.path.clone();
                let written =
                    tokio::task::spawn_blocking(move || write_atomically(&path, text.as_bytes()))
                        .await
                        .unwrap_or_else(|e| Err(std::io::Error::other(e.to_string())));
                match written {
                    Ok(()) => {
                        let old = self.table.value(i, &self.cfg);
                        self.values = values;
                        self.cfg = trial;
                        let _ = self.publish.send(self.cfg.clone());
                        ok = true;
                        tracing::info!(from = ?from, param = %id, old, new = self.table.value(i, &self.cfg), "parameter set");
                    }
                    Err(e) => {
                        tracing::error!(file = %self.path.display(), error = %e, "parameter file not written: set refused");
                        self.say(
                            MavSeverity::MAV_SEVERITY_ERROR,
                            &format!("{id}: not saved ({e}), unchanged"),
                        )
                        .await;
                    }
                }
            }
        }
        // Always answered, with the value now in force.
        let _ = self.to_gcs.send(self.value_msg(i)).await;
        ok
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interrupted_writes_are_cleaned_at_start_and_a_live_writers_file_is_kept() {
        let dir = std::env::temp_dir().join(format!("aeromanip-stale-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("aeromanip.params");
        // A pid no process has (above Linux's largest pid_max).
        let dead = dir.join(".aeromanip.params.tmp-4194399");
        let garbage = dir.join(".aeromanip.params.tmp-notapid");
        let mine = dir.join(format!(".aeromanip.params.tmp-{}", std::process::id()));
        let other = dir.join(".other.tmp-4194399");
        // (A write goes through this process's own temporary: first.)
        write_atomically(&path, b"# parameters\n").unwrap();
        for f in [&dead, &garbage, &mine, &other] {
            std::fs::write(f, b"half a file").unwrap();
        }
        assert_eq!(remove_stale_temporaries(&path), 2);
        assert!(!dead.exists() && !garbage.exists());
        assert!(mine.exists(), "a running process's write is left alone");
        assert!(other.exists(), "another file's temporaries are not ours");
        assert!(path.exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
