//! The scenario file (config/scenarios/*.toml): what to fly, how the plant
//! differs from the model, sensing noise and timed events. Paths inside are
//! relative to the scenario file.

use aeromanip::config::{Config, GainsFile};
use aeromanip::control::SigmaForm;
use aeromanip::trajectory::Trajectory;
use anyhow::{bail, Context, Result};
use serde::Deserialize;
use std::path::{Path, PathBuf};

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScenarioFile {
    pub name: String,
    /// s.
    pub duration: f64,
    /// Vehicle configuration; the embedded config/pelican.toml if absent.
    pub vehicle: Option<String>,
    /// Controller tuning (a gains file).
    pub gains: String,
    #[serde(default)]
    pub sigma_form: SigmaForm,
    /// Which σb the IK solves ζr at (Fig. 7 feeds back the controller's σb,r).
    #[serde(default)]
    pub ik_sigma: IkSigma,
    /// Rows per second in log.csv (metrics use every tick).
    pub log_rate_hz: f64,
    pub trajectory: TrajectoryChoice,
    pub noise: NoiseSpec,
    pub plant: PlantSpec,
    #[serde(default)]
    pub events: Vec<Event>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrajectoryChoice {
    /// Helix with a fixed end-effector orientation.
    pub fixed: String,
    /// The same helix with quintic orientation segments.
    pub quintic: String,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NoiseSpec {
    pub mean: f64,
    pub std: f64,
    pub seed: u64,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlantSpec {
    /// RK4 steps per control tick.
    pub substeps: usize,
    /// s; 0 for the paper's ideal rotors.
    pub motor_time_constant: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Event {
    /// Every element of N scaled by `factor` from time `at` on.
    ActuatorLoss { at: f64, factor: f64 },
    /// The end-effector grasps `mass` kg at rest.
    Pick { at: f64, mass: f64 },
    /// The payload is let go.
    Release { at: f64 },
}

impl Event {
    pub fn at(&self) -> f64 {
        match *self {
            Event::ActuatorLoss { at, .. } | Event::Pick { at, .. } | Event::Release { at } => at,
        }
    }
    pub fn label(&self) -> String {
        match *self {
            Event::ActuatorLoss { factor, .. } => format!("actuator loss ×{factor}"),
            Event::Pick { mass, .. } => format!("pick {:.0} g", mass * 1e3),
            Event::Release { .. } => "release".into(),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum IkSigma {
    /// The controller's σb,r of the previous tick (Fig. 7).
    #[default]
    Controller,
    /// The IK tracker's own plan (open loop in σ).
    Plan,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Orientation {
    Fixed,
    Quintic,
}

/// A scenario with everything it names loaded and checked.
#[derive(Debug, Clone)]
pub struct Scenario {
    pub file: ScenarioFile,
    pub path: PathBuf,
    pub config: Config,
    pub gains: GainsFile,
    pub trajectory: Trajectory,
}

fn resolve(base: &Path, rel: &str) -> PathBuf {
    let p = Path::new(rel);
    if p.is_absolute() {
        p.to_path_buf()
    } else {
        base.parent().unwrap_or(Path::new(".")).join(p)
    }
}

impl Scenario {
    pub fn load(path: &Path, orientation: Orientation, gains: Option<&Path>) -> Result<Scenario> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("{}: cannot read the scenario", path.display()))?;
        let file: ScenarioFile = toml::from_str(&text)
            .with_context(|| format!("{}: not a valid scenario", path.display()))?;
        let bad = |key: &str, why: String| -> anyhow::Error {
            let line = aeromanip::config::line_of_key(&text, key)
                .map(|l| format!(":{l}"))
                .unwrap_or_default();
            anyhow::anyhow!("{}{line}: {key}: {why}", path.display())
        };
        if !(file.duration > 0.0 && file.duration.is_finite()) {
            return Err(bad(
                "duration",
                format!("{} must be a positive number of seconds", file.duration),
            ));
        }
        if !(file.log_rate_hz > 0.0 && file.log_rate_hz.is_finite()) {
            return Err(bad(
                "log_rate_hz",
                format!("{} must be positive", file.log_rate_hz),
            ));
        }
        if !(file.noise.std >= 0.0 && file.noise.mean.is_finite() && file.noise.std.is_finite()) {
            return Err(bad(
                "noise.std",
                format!("{} must be a finite number ≥ 0", file.noise.std),
            ));
        }
        if file.plant.substeps == 0 || file.plant.substeps > 1000 {
            return Err(bad(
                "plant.substeps",
                format!("{} must lie in [1, 1000]", file.plant.substeps),
            ));
        }
        if file.plant.motor_time_constant.is_nan() || file.plant.motor_time_constant < 0.0 {
            return Err(bad(
                "plant.motor_time_constant",
                format!("{} must be ≥ 0", file.plant.motor_time_constant),
            ));
        }
        for (i, e) in file.events.iter().enumerate() {
            let at = e.at();
            if !(0.0..=file.duration).contains(&at) {
                return Err(bad(
                    &format!("events[{i}].at"),
                    format!("{at} lies outside [0, duration]"),
                ));
            }
            match *e {
                Event::ActuatorLoss { factor, .. } if !(factor > 0.0 && factor <= 1.0) => {
                    return Err(bad(
                        &format!("events[{i}].factor"),
                        format!("{factor} must lie in (0, 1]"),
                    ));
                }
                Event::Pick { mass, .. } if !(mass > 0.0 && mass.is_finite()) => {
                    return Err(bad(
                        &format!("events[{i}].mass"),
                        format!("{mass} must be positive"),
                    ));
                }
                _ => {}
            }
        }
        if file.events.windows(2).any(|w| w[1].at() < w[0].at()) {
            return Err(bad("events", "must be listed in time order".into()));
        }
        let config = match &file.vehicle {
            Some(v) => crate::files::config(&resolve(path, v))?,
            None => Config::embedded(),
        };
        let gains_path = match gains {
            Some(g) => g.to_path_buf(),
            None => resolve(path, &file.gains),
        };
        let gains = crate::files::gains(&gains_path)?;
        let traj_path = resolve(
            path,
            match orientation {
                Orientation::Fixed => &file.trajectory.fixed,
                Orientation::Quintic => &file.trajectory.quintic,
            },
        );
        let trajectory = crate::files::trajectory(&traj_path)?;
        if trajectory.duration() + 1e-9 < file.duration {
            bail!(
                "{}: trajectory {} lasts {} s, shorter than the scenario's {} s",
                path.display(),
                traj_path.display(),
                trajectory.duration(),
                file.duration
            );
        }
        Ok(Scenario {
            file,
            path: path.to_path_buf(),
            config,
            gains,
            trajectory,
        })
    }
}
