//! `mbmpc fmu controller|plant`: the command line of the packager.

use std::path::PathBuf;

use anyhow::Result;
use clap::Subcommand;

use super::package::{package, Options};
use super::Kind;

#[derive(Subcommand, Debug)]
pub enum FmuCmd {
    /// The MPC controller (state in, torques out) with a trained model.
    Controller {
        /// The model file (models/model-NNN.json of a run).
        #[arg(long)]
        model: PathBuf,
        #[arg(long)]
        config: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// FMI version: 2 or 3.
        #[arg(long, default_value_t = 2)]
        fmi: u8,
        /// The FMU library (default: libmbmpc_fmu.so beside the executable).
        #[arg(long)]
        library: Option<PathBuf>,
        #[arg(long = "set", value_name = "KEY=VALUE")]
        sets: Vec<String>,
    },
    /// The MuJoCo plant of the task (torques in, state out).
    Plant {
        #[arg(long)]
        config: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// FMI version: 2 or 3.
        #[arg(long, default_value_t = 2)]
        fmi: u8,
        /// The FMU library (default: libmbmpc_fmu.so beside the executable).
        #[arg(long)]
        library: Option<PathBuf>,
        #[arg(long = "set", value_name = "KEY=VALUE")]
        sets: Vec<String>,
    },
}

pub fn run(cmd: FmuCmd) -> Result<()> {
    let opts = match cmd {
        FmuCmd::Controller {
            model,
            config,
            out,
            fmi,
            library,
            sets,
        } => Options {
            kind: Kind::Controller,
            config,
            sets,
            model: Some(model),
            out,
            fmi,
            library,
        },
        FmuCmd::Plant {
            config,
            out,
            fmi,
            library,
            sets,
        } => Options {
            kind: Kind::Plant,
            config,
            sets,
            model: None,
            out,
            fmi,
            library,
        },
    };
    let p = package(&opts)?;
    println!(
        "{}: FMI {}.0 co-simulation FMU `{}`, {} variables, {} files",
        opts.out.display(),
        opts.fmi,
        p.model_identifier,
        p.variables.len(),
        p.files.len()
    );
    Ok(())
}
