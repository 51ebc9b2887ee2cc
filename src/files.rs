//! Reading what a configuration names: the core parses text, this reads it.
//!
//! Paths in a configuration file are relative to that file's directory. The
//! embedded configuration names files that are embedded too, so an installed
//! binary works from any directory; its state directory is the working one.

use aeromanip::config::{Config, GainsFile};
use aeromanip::trajectory::{parse_trajectory, Trajectory};
use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};

/// The files `config/pelican.toml` names, compiled in with it.
const EMBEDDED: &[(&str, &str)] = &[
    (
        "gains/rate_mode.toml",
        include_str!("../config/gains/rate_mode.toml"),
    ),
    (
        "gains/px4_sih.toml",
        include_str!("../config/gains/px4_sih.toml"),
    ),
    (
        "gains/dob_1khz.toml",
        include_str!("../config/gains/dob_1khz.toml"),
    ),
    (
        "gains/table2.toml",
        include_str!("../config/gains/table2.toml"),
    ),
    (
        "trajectories/helix.toml",
        include_str!("../config/trajectories/helix.toml"),
    ),
    (
        "trajectories/helix_fast.toml",
        include_str!("../config/trajectories/helix_fast.toml"),
    ),
    (
        "trajectories/helix_fixed.toml",
        include_str!("../config/trajectories/helix_fixed.toml"),
    ),
    (
        "trajectories/point_to_point.toml",
        include_str!("../config/trajectories/point_to_point.toml"),
    ),
];

/// Where a configuration came from, and so where its relative paths lead.
#[derive(Debug, Clone, PartialEq)]
pub enum Source {
    /// The embedded config/pelican.toml.
    Embedded,
    /// A file in this directory.
    Dir(PathBuf),
}

impl Source {
    pub fn of(config: Option<&Path>) -> Source {
        match config {
            None => Source::Embedded,
            Some(p) => Source::Dir(
                p.parent()
                    .filter(|d| !d.as_os_str().is_empty())
                    .map(Path::to_path_buf)
                    .unwrap_or_else(|| PathBuf::from(".")),
            ),
        }
    }

    /// A path the configuration names, on disk.
    pub fn path(&self, p: &str) -> PathBuf {
        match self {
            _ if Path::new(p).is_absolute() => PathBuf::from(p),
            Source::Embedded => PathBuf::from(p),
            Source::Dir(d) => d.join(p),
        }
    }

    /// The text of a file the configuration names, and its name for errors.
    pub fn read(&self, p: &str) -> Result<(String, String)> {
        if *self == Source::Embedded && !Path::new(p).is_absolute() {
            if let Some((_, text)) = EMBEDDED.iter().find(|(name, _)| *name == p) {
                return Ok((text.to_string(), format!("<embedded config/{p}>")));
            }
        }
        let path = self.path(p);
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("{}: cannot read", path.display()))?;
        Ok((text, path.display().to_string()))
    }
}

/// The vehicle configuration: the file, or the embedded one.
pub fn config(path: Option<&Path>) -> Result<Config> {
    let Some(p) = path else {
        return Ok(Config::embedded());
    };
    let text =
        std::fs::read_to_string(p).with_context(|| format!("{}: cannot read", p.display()))?;
    Config::from_toml_str(&text, &p.display().to_string()).context("configuration refused")
}

/// The one place the gains are chosen: `[control]`, overridden by the
/// tuning `daemon.gains` names (logged).
pub fn apply_gains(cfg: &mut Config, src: &Source) -> Result<GainsFile> {
    let (text, origin) = src.read(&cfg.daemon.gains).context("daemon.gains")?;
    let g = GainsFile::from_toml_str(&text, &origin).context("daemon.gains")?;
    tracing::info!(gains = %g.name, file = %origin, rate_hz = g.rate_hz, "controller tuning");
    cfg.control = g.control.clone();
    Ok(g)
}

/// `daemon.trajectory` then `daemon.trajectories`, in index order.
pub fn trajectories(cfg: &Config, src: &Source) -> Result<Vec<Trajectory>> {
    let d = &cfg.daemon;
    let names = std::iter::once(&d.trajectory).chain(&d.trajectories);
    let mut out = Vec::new();
    for (i, name) in names.enumerate() {
        let key = if i == 0 {
            "daemon.trajectory".to_string()
        } else {
            format!("daemon.trajectories[{}]", i - 1)
        };
        let (text, origin) = src.read(name).with_context(|| key.clone())?;
        out.push(parse_trajectory(&text, &origin).with_context(|| key.clone())?);
    }
    if d.trajectory_index >= out.len() {
        bail!(
            "daemon.trajectory_index = {}: only {} trajectories",
            d.trajectory_index,
            out.len()
        );
    }
    Ok(out)
}

/// The trajectory files a ground station put in `dir` (MAVLink FTP's
/// `/trajectories`), in name order, each checked as a configured one is at
/// start (planned inside the limits, with `ik.references = "planned"`),
/// or with the reason it cannot be flown: one bad upload never stops the
/// daemon from starting.
pub fn uploaded_trajectories(
    cfg: &Config,
    dir: &Path,
) -> Vec<(PathBuf, std::result::Result<Trajectory, String>)> {
    let planned = cfg.ik.references == aeromanip::config::References::Planned;
    uploaded_files(dir)
        .into_iter()
        .map(|(path, t)| {
            let checked = t.map_err(|e| format!("{e:#}")).and_then(|t| {
                if planned {
                    aeromanip::flight::companion::plan_within_limits(cfg, &t).map(|_| t)
                } else {
                    Ok(t)
                }
            });
            (path, checked)
        })
        .collect()
}

fn uploaded_files(dir: &Path) -> Vec<(PathBuf, Result<Trajectory>)> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Vec::new();
    };
    let mut paths: Vec<PathBuf> = entries
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "toml") && p.is_file())
        .collect();
    paths.sort();
    paths
        .into_iter()
        .map(|p| {
            let t = trajectory(&p);
            (p, t)
        })
        .collect()
}

/// A trajectory file named on the command line.
pub fn trajectory(path: &Path) -> Result<Trajectory> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("{}: cannot read", path.display()))?;
    Ok(parse_trajectory(&text, &path.display().to_string())?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_embedded_config_needs_no_files_and_a_file_resolves_beside_itself() {
        let mut cfg = Config::embedded();
        let dir = tempfile::tempdir().unwrap();
        let cwd = std::env::current_dir().unwrap();
        // Nothing on disk is read for the embedded configuration.
        apply_gains(&mut cfg, &Source::Embedded).unwrap();
        assert_eq!(trajectories(&cfg, &Source::Embedded).unwrap().len(), 2);
        assert_eq!(std::env::current_dir().unwrap(), cwd);
        // A copy of the config in another directory reads its own files.
        let src = Source::of(Some(&dir.path().join("vehicle.toml")));
        assert!(format!("{:#}", trajectories(&cfg, &src).unwrap_err())
            .contains("trajectories/helix_fixed.toml: cannot read"));
        std::fs::create_dir_all(dir.path().join("trajectories")).unwrap();
        for f in ["helix_fixed.toml", "point_to_point.toml"] {
            let (text, _) = Source::Embedded.read(&format!("trajectories/{f}")).unwrap();
            std::fs::write(dir.path().join("trajectories").join(f), text).unwrap();
        }
        assert_eq!(trajectories(&cfg, &src).unwrap().len(), 2);
        assert_eq!(
            Source::of(Some(Path::new("v.toml"))),
            Source::Dir(PathBuf::from("."))
        );
    }
}
