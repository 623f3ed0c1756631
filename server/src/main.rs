//! The `chaoslab` binary. It only parses the command line and hands over to
//! `chaoslab_server::cli`; every failure becomes one line on stderr and an
//! exit status, never a panic message.

use std::process::ExitCode;

use clap::Parser;

fn main() -> ExitCode {
    let cli = chaoslab_server::cli::Cli::parse();
    match chaoslab_server::cli::run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(error) => {
            eprintln!("chaoslab: {error}");
            ExitCode::from(error.exit_code())
        }
    }
}
