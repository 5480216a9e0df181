//! `mbmpc sweep CONFIG... --seeds N --jobs J`: every config × seed as an independent
//! `mbmpc run` child, J at a time, each on its own UDP port and channel prefix so that
//! no two runs hear each other; a failed run is reported and the others go on. At the
//! end, `mbmpc report` over the runs that finished: per method (config) and iteration
//! the mean ± σ across seeds, figures with ±σ bands.
//!
//! Layout: `OUT/runs/<config stem>-seed<s>/` (each a normal run directory with a `label`
//! file naming its method), `OUT/logs/<run>.log` (the runner's output),
//! `OUT/commands.txt` (one `mbmpc run` command line per run, e.g. for a Slurm job array),
//! `OUT/sweep.csv` (what happened to each run), `OUT/report/`.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};

use crate::run::{spawn_role, ChildGuard};

/// Options of `mbmpc sweep`.
#[derive(Debug, Clone, Default)]
pub struct SweepOptions {
    pub configs: Vec<PathBuf>,
    /// Seeds 1..=seeds.
    pub seeds: u64,
    /// Runs at the same time (at least 1).
    pub jobs: usize,
    /// Sweep directory; default `sweeps/<UTC time>`.
    pub out: Option<PathBuf>,
    /// Run k (0-based, config-major) uses UDP port `port_base + k`.
    pub port_base: u16,
    /// Overrides for every run.
    pub sets: Vec<String>,
    /// `--record` for every run.
    pub record: bool,
    /// Only write commands.txt and print the command lines.
    pub dry_run: bool,
}

/// One run of a sweep.
#[derive(Debug, Clone)]
pub struct SweepRun {
    pub index: usize,
    pub config: PathBuf,
    /// The method's name: the config's file stem.
    pub label: String,
    pub seed: u64,
    pub url: String,
    pub prefix: String,
    pub dir: PathBuf,
    pub log: PathBuf,
    pub args: Vec<String>,
}

/// What a sweep did.
#[derive(Debug, Clone)]
pub struct SweepSummary {
    pub dir: PathBuf,
    pub total: usize,
    pub failed: usize,
    /// The report over the finished runs, if any finished.
    pub report: Option<crate::report::ReportOutput>,
}

/// The runs of a sweep, in order (config-major, then seed).
pub fn plan(opts: &SweepOptions, out: &Path) -> Result<Vec<SweepRun>> {
    if opts.seeds == 0 {
        bail!("--seeds must be at least 1");
    }
    let mut runs = Vec::new();
    let mut labels: Vec<String> = Vec::new();
    for config in &opts.configs {
        let config = std::fs::canonicalize(config)
            .with_context(|| format!("config {}", config.display()))?;
        let mut label = config
            .file_stem()
            .map_or("config".into(), |s| s.to_string_lossy().into_owned());
        if labels.contains(&label) {
            label = format!("{label}-{}", labels.len());
        }
        labels.push(label.clone());
        for seed in 1..=opts.seeds {
            let index = runs.len();
            let port = u32::from(opts.port_base) + index as u32;
            if port > 65_535 {
                bail!(
                    "--port-base {} leaves no port for run {index}",
                    opts.port_base
                );
            }
            let url = format!("udpm://239.255.76.67:{port}?ttl=0");
            let prefix = format!("MBMPC_S{index}_");
            let name = format!("{label}-seed{seed}");
            let dir = out.join("runs").join(&name);
            let log = out.join("logs").join(format!("{name}.log"));
            let mut args = vec![
                "run".to_string(),
                config.display().to_string(),
                "--out".into(),
                dir.display().to_string(),
                "--no-report".into(),
                "--label".into(),
                label.clone(),
            ];
            if opts.record {
                args.push("--record".into());
            }
            for s in &opts.sets {
                args.push("--set".into());
                args.push(s.clone());
            }
            for s in [
                format!("experiment.seed={seed}"),
                format!("lcm.url=\"{url}\""),
                format!("lcm.prefix=\"{prefix}\""),
            ] {
                args.push("--set".into());
                args.push(s);
            }
            runs.push(SweepRun {
                index,
                config: config.clone(),
                label: label.clone(),
                seed,
                url,
                prefix,
                dir,
                log,
                args,
            });
        }
    }
    Ok(runs)
}

/// A shell-quoted command line.
fn shell_line(args: &[String]) -> String {
    let q = |a: &str| {
        if a.chars()
            .all(|c| c.is_ascii_alphanumeric() || "-_./=:".contains(c))
        {
            a.to_string()
        } else {
            format!("'{}'", a.replace('\'', "'\\''"))
        }
    };
    let mut s = "mbmpc".to_string();
    for a in args {
        s.push(' ');
        s.push_str(&q(a));
    }
    s
}

/// Fails on a config (with the sweep's `--set`s) that does not load, or whose plant is
/// external (`plant.external`): a sweep gives every run channels of its own, where no
/// plant of the user's is.
fn check_configs(opts: &SweepOptions) -> Result<()> {
    for config in &opts.configs {
        if crate::config::load(config, &opts.sets)?
            .config
            .plant
            .external
        {
            bail!(
                "{}: plant.external = true: a sweep gives every run channels of its own, \
                 where no plant of the user's is; run such a config with mbmpc run, one \
                 run at a time",
                config.display()
            );
        }
    }
    Ok(())
}

/// Runs the sweep.
pub fn sweep(opts: &SweepOptions) -> Result<SweepSummary> {
    check_configs(opts)?;
    let out = opts
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("sweeps").join(crate::run::utc_stamp()));
    std::fs::create_dir_all(out.join("runs"))?;
    std::fs::create_dir_all(out.join("logs"))?;
    let out = std::fs::canonicalize(&out)?;
    let runs = plan(opts, &out)?;
    let mut commands = String::new();
    for r in &runs {
        let _ = writeln!(commands, "{}", shell_line(&r.args));
    }
    std::fs::write(out.join("commands.txt"), &commands)?;
    if opts.dry_run {
        print!("{commands}");
        return Ok(SweepSummary {
            dir: out,
            total: runs.len(),
            failed: 0,
            report: None,
        });
    }
    for r in &runs {
        if r.dir.join("iterations.csv").exists() || r.dir.join("dataset.csv").exists() {
            bail!(
                "{} already holds a run: use another --out (or continue that run with `mbmpc run --resume`)",
                r.dir.display()
            );
        }
    }
    crate::proc::install_signal_handlers();
    let jobs = opts.jobs.max(1);
    println!(
        "sweep: {} runs ({} configs × {} seeds), {jobs} at a time, in {}",
        runs.len(),
        opts.configs.len(),
        opts.seeds,
        out.display()
    );
    let started = Instant::now();
    let mut pending: std::collections::VecDeque<&SweepRun> = runs.iter().collect();
    let mut active: Vec<(&SweepRun, ChildGuard, Instant)> = Vec::new();
    let mut results: Vec<(usize, String, f64)> = Vec::new();
    while !pending.is_empty() || !active.is_empty() {
        if crate::proc::stopping() {
            for (_, c, _) in &mut active {
                c.kill();
            }
            bail!("interrupted; finished runs are in {}", out.display());
        }
        while active.len() < jobs {
            let Some(r) = pending.pop_front() else { break };
            let name = format!("{}-seed{}", r.label, r.seed);
            match spawn_role(&name, &r.args, &r.log, &r.url) {
                Ok(child) => active.push((r, child, Instant::now())),
                Err(e) => {
                    println!("sweep: {name} could not start: {e:#}");
                    results.push((r.index, format!("failed to start: {e}"), 0.0));
                }
            }
        }
        let mut k = 0;
        while k < active.len() {
            if let Some(status) = active[k].1.exited() {
                let (r, child, t0) = active.remove(k);
                let secs = t0.elapsed().as_secs_f64();
                let name = format!("{}-seed{}", r.label, r.seed);
                if status.success() {
                    println!("sweep: {name} finished in {secs:.1} s");
                    results.push((r.index, "ok".into(), secs));
                } else {
                    println!(
                        "sweep: {name} FAILED ({status}) after {secs:.1} s; log {}:\n{}",
                        child.log.display(),
                        child.log_tail()
                    );
                    results.push((r.index, format!("failed ({status})"), secs));
                }
            } else {
                k += 1;
            }
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    results.sort_by_key(|r| r.0);
    let mut csv = "index,config,label,seed,url,prefix,dir,status,seconds\n".to_string();
    for (i, status, secs) in &results {
        let r = &runs[*i];
        let _ = writeln!(
            csv,
            "{},{},{},{},{},{},{},{},{:.1}",
            r.index,
            r.config.display(),
            r.label,
            r.seed,
            r.url,
            r.prefix,
            r.dir.display(),
            status,
            secs
        );
    }
    std::fs::write(out.join("sweep.csv"), csv)?;
    let ok: Vec<PathBuf> = results
        .iter()
        .filter(|r| r.1 == "ok")
        .map(|r| runs[r.0].dir.clone())
        .collect();
    let failed = runs.len() - ok.len();
    let report = if ok.is_empty() {
        None
    } else {
        let rep = crate::report::report(&ok, Some(&out.join("report")))?;
        println!("{}", rep.summary);
        Some(rep)
    };
    println!(
        "sweep finished in {:.1} s: {} of {} runs ok{}; {}",
        started.elapsed().as_secs_f64(),
        ok.len(),
        runs.len(),
        if failed > 0 {
            format!(", {failed} FAILED (see sweep.csv)")
        } else {
            String::new()
        },
        out.join("report").display()
    );
    Ok(SweepSummary {
        dir: out,
        total: runs.len(),
        failed,
        report,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_run_has_its_own_port_prefix_and_dir() {
        let repo = Path::new(env!("CARGO_MANIFEST_DIR"));
        let opts = SweepOptions {
            configs: vec![
                repo.join("configs/cartpole-cem.toml"),
                repo.join("configs/cartpole-shooting.toml"),
            ],
            seeds: 3,
            jobs: 2,
            port_base: 17_400,
            ..Default::default()
        };
        let runs = plan(&opts, Path::new("/tmp/s")).unwrap();
        assert_eq!(runs.len(), 6);
        let mut ports: Vec<&str> = runs.iter().map(|r| r.url.as_str()).collect();
        ports.dedup();
        assert_eq!(ports.len(), 6);
        assert_eq!(runs[3].label, "cartpole-shooting");
        assert_eq!(runs[3].seed, 1);
        assert!(runs[5].args.contains(&"experiment.seed=3".to_string()));
        assert!(runs.iter().all(|r| r.url.ends_with("?ttl=0")));
        assert_ne!(runs[0].prefix, runs[1].prefix);
        assert!(
            shell_line(&runs[0].args).contains("'lcm.url=\"udpm://239.255.76.67:17400?ttl=0\"'")
        );
    }
}
