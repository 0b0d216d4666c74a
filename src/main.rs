//! `runcast`: the command-line front end. It only parses arguments and wires the library's
//! stages together; all rendering lives in the `runcast` crate.

/// `eprintln!` that never panics: a closed standard error (`2>&-`) only loses the note.
macro_rules! note {
    ($($t:tt)*) => {{
        use std::io::Write as _;
        let _ = writeln!(std::io::stderr(), $($t)*);
    }};
}

mod bench;
mod cli;

use anyhow::Result;
use clap::Parser;

fn main() {
    let args = match cli::Args::try_parse() {
        Ok(a) => a,
        // A value refused (a number out of range) is one line, as every error after parsing
        // is; clap's other errors keep their usage lines.
        Err(e) if e.kind() == clap::error::ErrorKind::ValueValidation => {
            let text = e.render().to_string();
            let first = text.lines().next().unwrap_or_default();
            note!("runcast: {}", one_line(first));
            std::process::exit(2);
        }
        Err(e) => e.exit(),
    };
    if let Err(e) = run(args) {
        // A reader of standard output that went away (`runcast bench | head`) is the end of
        // the output it wanted, not a failure.
        let gone = e.chain().any(|c| {
            c.downcast_ref::<std::io::Error>()
                .is_some_and(|e| e.kind() == std::io::ErrorKind::BrokenPipe)
        });
        if gone {
            std::process::exit(0);
        }
        // The chain, less the causes whose text a message above already carries (an I/O
        // error's message names its cause, which is also its source).
        let mut msg = e.to_string();
        for c in e.chain().skip(1) {
            let s = c.to_string();
            if !msg.contains(&s) {
                msg = format!("{msg}: {s}");
            }
        }
        note!("runcast: error: {}", one_line(&msg));
        std::process::exit(1);
    }
}

/// An error on one line: a header value or file name with a line break or another control
/// character in it is shown escaped, not as a second line of the error, and a message of
/// hostile length (a megabyte header line quoted in it) is cut.
fn one_line(msg: &str) -> String {
    const MAX: usize = 4000;
    let mut out = String::new();
    for c in msg.chars() {
        if out.len() >= MAX {
            out.push_str(" …");
            break;
        }
        if c.is_control() || matches!(c, '\u{2028}' | '\u{2029}') {
            out.extend(c.escape_default());
        } else {
            out.push(c);
        }
    }
    out
}

fn run(args: cli::Args) -> Result<()> {
    match args.command {
        cli::Command::Info(a) => cli::info(a),
        cli::Command::Render(a) => cli::render(a),
        cli::Command::Bench(a) => bench::run(a),
        cli::Command::View(a) => cli::view(a),
    }
}
