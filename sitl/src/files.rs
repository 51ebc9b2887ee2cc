//! Reading the files a scenario or the SITL's config names (the core only
//! parses text).

use aeromanip::config::{Config, GainsFile};
use aeromanip::trajectory::{parse_trajectory, Trajectory};
use anyhow::{Context, Result};
use std::path::Path;

fn text(path: &Path) -> Result<String> {
    std::fs::read_to_string(path).with_context(|| format!("{}: cannot read", path.display()))
}

pub fn config(path: &Path) -> Result<Config> {
    Ok(Config::from_toml_str(
        &text(path)?,
        &path.display().to_string(),
    )?)
}

pub fn gains(path: &Path) -> Result<GainsFile> {
    Ok(GainsFile::from_toml_str(
        &text(path)?,
        &path.display().to_string(),
    )?)
}

pub fn trajectory(path: &Path) -> Result<Trajectory> {
    Ok(parse_trajectory(&text(path)?, &path.display().to_string())?)
}
