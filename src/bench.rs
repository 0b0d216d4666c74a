use anyhow::Result;
use clap::Args;

#[derive(Args, Debug)]
pub struct BenchArgs {
    pub volumes: Vec<String>,
}

pub fn run(_a: BenchArgs) -> Result<()> {
    anyhow::bail!("not yet")
}
