//! `flexstate` binary: parse the command line, run it, print the result or the error.

use std::process::ExitCode;

use clap::Parser;

fn main() -> ExitCode {
    let cli = flexstate::cli::Cli::parse();
    match flexstate::cli::run(cli) {
        Ok(out) => {
            print!("{out}");
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
