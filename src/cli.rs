//! The command line of the `mbmpc` binary: one subcommand per process role.

use std::path::PathBuf;

use anyhow::Result;
use clap::{Parser, Subcommand};

use crate::config;

#[derive(Parser, Debug)]
#[command(
    name = "mbmpc",
    version,
    about = "Model-based RL with MPC over a learned dynamics model, as LCM processes around a MuJoCo plant"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Cmd,
}

#[derive(Subcommand, Debug)]
pub enum Cmd {
    /// The MuJoCo plant: publishes STATE, applies COMMAND, resets on EPISODE.
    Sim {
        config: PathBuf,
        #[arg(long = "set", value_name = "KEY=VALUE")]
        sets: Vec<String>,
    },
    /// The controller: answers each STATE with a COMMAND (random, PD or MPC).
    Control {
        config: PathBuf,
        #[arg(long = "set", value_name = "KEY=VALUE")]
        sets: Vec<String>,
    },
    /// The logger: appends transitions to DIR/dataset.csv, publishes EPISODE_REPORT.
    Log {
        config: PathBuf,
        #[arg(long)]
        out: PathBuf,
        #[arg(long = "set", value_name = "KEY=VALUE")]
        sets: Vec<String>,
    },
    /// Fits the dynamics model to a data set and writes the model file.
    Train {
        config: PathBuf,
        #[arg(long)]
        data: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Iteration the model is for (metadata and seed). Default 1.
        #[arg(long, default_value_t = 1)]
        iteration: i32,
        /// Do not publish MODEL on LCM.
        #[arg(long)]
        no_publish: bool,
        #[arg(long = "set", value_name = "KEY=VALUE")]
        sets: Vec<String>,
    },
    /// Runs a whole experiment (thesis Algorithm 1) as child processes.
    Run {
        config: PathBuf,
        /// Run directory. Default runs/<task>-<planner>-seed<seed>-<UTC time>.
        #[arg(long)]
        out: Option<PathBuf>,
        #[arg(long = "set", value_name = "KEY=VALUE")]
        sets: Vec<String>,
        /// No per-iteration lines.
        #[arg(long)]
        quiet: bool,
    },
    /// Packages the MPC controller or the MuJoCo plant as an FMI Co-Simulation FMU.
    Fmu {
        #[command(subcommand)]
        what: crate::fmu::cli::FmuCmd,
    },
    /// Measures the target joint positions and tracked points of a keyframe.
    Targets {
        config: PathBuf,
        /// Keyframe of the plant's MJCF. Default "inserted".
        #[arg(long, default_value = "inserted")]
        keyframe: String,
    },
}

pub fn main_result(cli: Cli) -> Result<()> {
    match cli.command {
        Cmd::Sim { config: c, sets } => {
            crate::proc::install_signal_handlers();
            crate::sim::process::run(&config::load(&c, &sets)?.config)
        }
        Cmd::Control { config: c, sets } => {
            crate::proc::install_signal_handlers();
            crate::control::run(&config::load(&c, &sets)?.config)
        }
        Cmd::Log {
            config: c,
            out,
            sets,
        } => {
            crate::proc::install_signal_handlers();
            crate::logger::run(&config::load(&c, &sets)?.config, &out)
        }
        Cmd::Train {
            config: c,
            data,
            out,
            iteration,
            no_publish,
            sets,
        } => crate::train_cmd::run(
            &config::load(&c, &sets)?.config,
            &data,
            &out,
            iteration,
            !no_publish,
        ),
        Cmd::Run {
            config: c,
            out,
            sets,
            quiet,
        } => {
            let opts = crate::run::RunOptions { out, sets, quiet };
            crate::run::run(&c, &opts).map(|_| ())
        }
        Cmd::Fmu { what } => crate::fmu::cli::run(what),
        Cmd::Targets {
            config: c,
            keyframe,
        } => {
            let cfg = config::load(&c, &[])?.config;
            let (q, p) = crate::sim::plant::measure_targets(&cfg.plant, &keyframe)?;
            println!("q_r = {q:?}");
            println!("p_r = {p:?}");
            Ok(())
        }
    }
}
