//! The command line of the `mbmpc` binary: one subcommand per process role.
//!
//! The subcommands' doc comments are clap's help text, printed as written, so their
//! placeholders (`runs/<task>-…`) are not HTML to rustdoc.
#![allow(rustdoc::invalid_html_tags)]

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
        /// Episode of the iteration the model is for (its seed; `[experiment] refit =
        /// "episode"`). Default 0: the iteration's model.
        #[arg(long, default_value_t = 0)]
        episode: i32,
        /// Start from this model's weights instead of random ones (`[model] warm_start`;
        /// re-expressed for the new data's normalisation).
        #[arg(long, value_name = "MODEL")]
        init: Option<PathBuf>,
        /// Do not publish MODEL on LCM.
        #[arg(long)]
        no_publish: bool,
        #[arg(long = "set", value_name = "KEY=VALUE")]
        sets: Vec<String>,
    },
    /// Runs a whole experiment (thesis Algorithm 1) as child processes.
    Run {
        /// The experiment config (not with --resume: the run's own config.toml is used).
        #[arg(required_unless_present = "resume")]
        config: Option<PathBuf>,
        /// Run directory. Default runs/<task>-<planner>-seed<seed>-<UTC time>.
        #[arg(long, conflicts_with = "resume")]
        out: Option<PathBuf>,
        #[arg(long = "set", value_name = "KEY=VALUE")]
        sets: Vec<String>,
        /// No progress bar and no per-iteration lines (errors only).
        #[arg(long, short)]
        quiet: bool,
        /// Also a line per episode.
        #[arg(long, short, conflicts_with = "quiet")]
        verbose: bool,
        /// Continue the run in DIR after its last fully completed iteration.
        #[arg(long, value_name = "DIR")]
        resume: Option<PathBuf>,
        /// Also write all LCM traffic of the run to DIR/traffic.lcmlog (LCM event log).
        #[arg(long)]
        record: bool,
        /// Do not write DIR/report/ at the end.
        #[arg(long)]
        no_report: bool,
        /// The method's name in reports (written to DIR/label). Default: the planner kind.
        #[arg(long)]
        label: Option<String>,
    },
    /// Plays the learned skill: episodes of MPC over a run's model, without exploration
    /// or learning, in a directory of their own (RUN/play-<UTC time>/ by default).
    Play {
        /// The run directory: its config.toml and, by default, its newest model.
        run: PathBuf,
        /// Episodes to play.
        #[arg(long, short = 'n', default_value_t = 10)]
        episodes: usize,
        /// The model file instead of the run's newest (an ensemble's members beside it).
        #[arg(long)]
        model: Option<PathBuf>,
        /// Keep the run's epsilon-greedy exploration (default: every step the planner's).
        #[arg(long)]
        explore: bool,
        /// Where the episodes go. Default RUN/play-<UTC time>.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Overrides of the run's config (lcm.url, plant.external, lcm.mode, ...).
        #[arg(long = "set", value_name = "KEY=VALUE")]
        sets: Vec<String>,
        /// No progress bar (errors and the summary only).
        #[arg(long, short)]
        quiet: bool,
        /// Also a line per episode.
        #[arg(long, short, conflicts_with = "quiet")]
        verbose: bool,
        /// Also write all LCM traffic to DIR/traffic.lcmlog.
        #[arg(long)]
        record: bool,
    },
    /// Figures and comparison tables from run directories (DIR/report/ for one run).
    Report {
        #[arg(required = true)]
        dirs: Vec<PathBuf>,
        /// Where the figures and summary.md go. Default DIR/report for one run, else
        /// report/ in the runs' common parent folder.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Runs every config × seed as independent runs, J at a time, then a summary.
    Sweep {
        #[arg(required = true)]
        configs: Vec<PathBuf>,
        /// Seeds 1..=N (experiment.seed).
        #[arg(long, default_value_t = 3)]
        seeds: u64,
        /// Runs at the same time.
        #[arg(long, short, default_value_t = 1)]
        jobs: usize,
        /// Sweep directory: runs/<config>-seed<k>/, report/. Default sweeps/<UTC time>.
        #[arg(long)]
        out: Option<PathBuf>,
        /// First UDP port; run k (0-based) uses port_base + k. Default 17400.
        #[arg(long, default_value_t = 17400)]
        port_base: u16,
        /// Overrides applied to every run.
        #[arg(long = "set", value_name = "KEY=VALUE")]
        sets: Vec<String>,
        /// Record each run's LCM traffic (see `run --record`).
        #[arg(long)]
        record: bool,
        /// Only write OUT/commands.txt (one `mbmpc run` line per run) and print it.
        #[arg(long)]
        dry_run: bool,
    },
    /// Times the planners on the thesis' settings beside the machine's matmul rate.
    Bench {
        /// Print one JSON object instead of the table.
        #[arg(long)]
        json: bool,
        /// Threads per planner (and for the roofline). Default 1.
        #[arg(long, default_value_t = 1)]
        threads: usize,
        /// Timed plans per planner after the warm-up. Default 200.
        #[arg(long, default_value_t = 200)]
        plans: usize,
        /// Plan over an ensemble of N models (`[model] ensemble`; the insertion configs
        /// use 5). Default 1.
        #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=16))]
        ensemble: u64,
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

/// An error and its causes as one line, `outer: cause: cause`, leaving out a cause whose
/// text the line already has (many of our errors print their source themselves).
pub fn error_chain(e: &anyhow::Error) -> String {
    let mut line = String::new();
    for cause in e.chain() {
        let text = cause.to_string();
        if line.contains(&text) {
            continue;
        }
        if !line.is_empty() {
            line.push_str(": ");
        }
        line.push_str(&text);
    }
    line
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
            episode,
            init,
            no_publish,
            sets,
        } => crate::train_cmd::run(
            &config::load(&c, &sets)?.config,
            &data,
            &out,
            iteration,
            episode,
            init.as_deref(),
            !no_publish,
        ),
        Cmd::Run {
            config: c,
            out,
            sets,
            quiet,
            verbose,
            resume,
            record,
            no_report,
            label,
        } => {
            let opts = crate::run::RunOptions {
                out,
                sets,
                quiet,
                verbose,
                record,
                report: !no_report,
                label,
            };
            match resume {
                Some(dir) => crate::run::resume(&dir, &opts).map(|_| ()),
                None => {
                    let c = c.ok_or_else(|| anyhow::anyhow!("a config is needed"))?;
                    crate::run::run(&c, &opts).map(|_| ())
                }
            }
        }
        Cmd::Play {
            run,
            episodes,
            model,
            explore,
            out,
            sets,
            quiet,
            verbose,
            record,
        } => {
            let opts = crate::play::PlayOptions {
                run,
                model,
                episodes,
                explore,
                run_opts: crate::run::RunOptions {
                    out,
                    sets,
                    quiet,
                    verbose,
                    record,
                    report: false,
                    label: None,
                },
            };
            let s = crate::play::play(&opts)?;
            println!(
                "play: {}/{} successes with {} (epsilon {}); state cost {:.4e}, input cost {:.4e} \
                 per episode; compute {:.2} ms per step, {:.2} at most; {} faults; {:.1} s",
                s.successes,
                s.episodes,
                s.model.display(),
                s.epsilon,
                s.state_cost_mean,
                s.input_cost_mean,
                s.compute_ms_mean,
                s.compute_ms_max,
                s.faults,
                s.seconds
            );
            println!("episodes: {}", s.dir.join("episodes.csv").display());
            Ok(())
        }
        Cmd::Report { dirs, out } => {
            let r = crate::report::report(&dirs, out.as_deref())?;
            println!("{}", r.summary);
            println!("report written to {}", r.dir.display());
            Ok(())
        }
        Cmd::Sweep {
            configs,
            seeds,
            jobs,
            out,
            port_base,
            sets,
            record,
            dry_run,
        } => {
            let opts = crate::sweep::SweepOptions {
                configs,
                seeds,
                jobs,
                out,
                port_base,
                sets,
                record,
                dry_run,
            };
            let s = crate::sweep::sweep(&opts)?;
            if s.failed > 0 {
                anyhow::bail!(
                    "{} of {} runs failed (see {})",
                    s.failed,
                    s.total,
                    s.dir.display()
                );
            }
            Ok(())
        }
        Cmd::Bench {
            json,
            threads,
            plans,
            ensemble,
        } => {
            let opts = crate::bench::BenchOptions {
                threads,
                plans,
                ensemble: ensemble as usize,
                ..Default::default()
            };
            crate::bench::main(&opts, json)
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

#[cfg(test)]
mod tests {
    use super::error_chain;

    #[test]
    fn error_chain_names_each_cause_once() {
        let io = std::io::Error::new(std::io::ErrorKind::NotFound, "no such file");
        let inner = anyhow::Error::new(io).context("cannot read a.toml: no such file");
        let e = inner.context("loading the run");
        assert_eq!(
            error_chain(&e),
            "loading the run: cannot read a.toml: no such file"
        );
        let plain = anyhow::anyhow!("bad").context("outer");
        assert_eq!(error_chain(&plain), "outer: bad");
    }
}
