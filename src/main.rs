//! `runcast`: the command-line front end. It only parses arguments and wires the library's
//! stages together; all rendering lives in the `runcast` crate.

mod bench;
mod cli;

use anyhow::Result;
use clap::Parser;

fn main() {
    let args = cli::Args::parse();
    if let Err(e) = run(args) {
        eprintln!("runcast: error: {e:#}");
        std::process::exit(1);
    }
}

fn run(args: cli::Args) -> Result<()> {
    match args.command {
        cli::Command::Info(a) => cli::info(a),
        cli::Command::Render(a) => cli::render(a),
        cli::Command::Bench(a) => bench::run(a),
        cli::Command::View(a) => cli::view(a),
    }
}
