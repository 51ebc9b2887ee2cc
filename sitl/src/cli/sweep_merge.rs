//! `aeromanip-sitl sweep-merge`: the shards of one sweep, joined.

use super::sweep::conclude;
use super::Failure;
use aeromanip_sitl::sim::sweep_file::{merge, SweepFile};
use anyhow::{anyhow, Context};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// The shards' sweep.json files, in any order.
    #[arg(required = true)]
    files: Vec<PathBuf>,
    /// Write the merged sweep.json here.
    #[arg(long)]
    out: Option<PathBuf>,
}

pub fn run(a: Args) -> Result<(), Failure> {
    let mut files = Vec::with_capacity(a.files.len());
    for p in &a.files {
        let name = p.display().to_string();
        let text = std::fs::read_to_string(p).with_context(|| format!("{name}: cannot read"))?;
        let f: SweepFile = serde_json::from_str(&text)
            .with_context(|| format!("{name}: not a sweep.json of this version"))?;
        files.push((name, f));
    }
    let whole = merge(files).map_err(|e| Failure::Input(anyhow!(e)))?;
    println!(
        "merged {} shard(s): {} runs",
        a.files.len(),
        whole.runs.len()
    );
    conclude(&whole, a.out.as_deref())
}
