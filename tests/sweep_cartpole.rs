//! `mbmpc sweep`: configs × seeds as independent runs, two at a time, each on its own
//! port and channel prefix; a broken config's runs fail and are reported without
//! stopping the others; the summary's mean ± σ across seeds matches the runs' files.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use common::{unique_lcm_url, ChildGuard};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn iteration_row(run: &Path, it: usize) -> Vec<String> {
    let text = std::fs::read_to_string(run.join("iterations.csv")).unwrap();
    text.lines()
        .nth(it)
        .unwrap()
        .split(',')
        .map(str::to_string)
        .collect()
}

fn mean_sd(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n;
    let var = v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0);
    (m, var.sqrt())
}

#[test]
fn sweep_runs_configs_times_seeds_and_summarises() {
    let dir = tempfile::tempdir().unwrap();
    let broken = dir.path().join("broken.toml");
    let smoke = std::fs::read_to_string(repo().join("configs/cartpole-smoke.toml")).unwrap();
    let text = smoke.replace("../sim/cartpole.xml", "/nonexistent/cartpole.xml");
    assert_ne!(text, smoke);
    std::fs::write(&broken, text).unwrap();
    let out = dir.path().join("sweep");
    let url = unique_lcm_url();
    let port: u16 = url
        .rsplit(':')
        .next()
        .and_then(|p| p.split('?').next())
        .and_then(|p| p.parse().ok())
        .unwrap();
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_mbmpc"));
    cmd.arg("sweep")
        .arg(repo().join("configs/cartpole-smoke.toml"))
        .arg(&broken)
        .arg(repo().join("configs/cartpole-shooting.toml"))
        .args(["--seeds", "2", "--jobs", "2"])
        .arg("--port-base")
        .arg(port.to_string())
        .arg("--out")
        .arg(&out);
    for s in [
        "experiment.iterations=2",
        "experiment.episodes=2",
        "initial.episodes=10",
        "model.epochs=40",
    ] {
        cmd.arg("--set").arg(s);
    }
    let mut sweep = ChildGuard::spawn("sweep", cmd).unwrap();
    let status = sweep.wait_timeout(Duration::from_secs(300));
    let log = sweep.log();
    assert!(
        status.is_some_and(|s| !s.success()),
        "a sweep with failed runs exits non-zero\n{log}"
    );
    assert!(log.contains("broken-seed1 FAILED"), "{log}");
    assert!(log.contains("4 of 6 runs ok"), "{log}");
    let table = std::fs::read_to_string(out.join("sweep.csv")).unwrap();
    assert_eq!(table.lines().count(), 7);
    assert_eq!(table.matches(",ok,").count(), 4, "{table}");
    // Each run its own port and prefix.
    let mut urls: Vec<&str> = table
        .lines()
        .skip(1)
        .map(|l| l.split(',').nth(4).unwrap())
        .collect();
    urls.sort_unstable();
    urls.dedup();
    assert_eq!(urls.len(), 6);
    for name in ["cartpole-smoke", "cartpole-shooting"] {
        for seed in 1..=2 {
            let run = out.join(format!("runs/{name}-seed{seed}"));
            let cfg = std::fs::read_to_string(run.join("config.toml")).unwrap();
            assert!(
                cfg.contains(&format!("seed = {seed}")),
                "{name} seed {seed}"
            );
            assert_eq!(
                std::fs::read_to_string(run.join("iterations.csv"))
                    .unwrap()
                    .lines()
                    .count(),
                3
            );
        }
    }
    // The seeds differ, so the runs do too.
    let a = std::fs::read(out.join("runs/cartpole-smoke-seed1/dataset.csv")).unwrap();
    let b = std::fs::read(out.join("runs/cartpole-smoke-seed2/dataset.csv")).unwrap();
    assert_ne!(a, b);
    // summary.md: per iteration, mean ± σ across the two seeds.
    let summary = std::fs::read_to_string(out.join("report/summary.md")).unwrap();
    for name in ["cartpole-smoke", "cartpole-shooting"] {
        let rows: Vec<Vec<String>> = (1..=2)
            .map(|s| iteration_row(&out.join(format!("runs/{name}-seed{s}")), 2))
            .collect();
        let cost: Vec<f64> = rows.iter().map(|r| r[3].parse().unwrap()).collect();
        let input: Vec<f64> = rows.iter().map(|r| r[4].parse().unwrap()).collect();
        let (cm, cs) = mean_sd(&cost);
        let (im, is) = mean_sd(&input);
        let want = format!("| {name} | 2 | 2 | ");
        let line = summary
            .lines()
            .find(|l| l.starts_with(&want))
            .unwrap_or_else(|| panic!("no per-iteration row {want}\n{summary}"));
        assert!(
            line.contains(&format!("{cm:.2e} ± {cs:.2e}")),
            "{line} vs {cm:.2e} ± {cs:.2e}"
        );
        assert!(line.contains(&format!("{im:.0} ± {is:.0}")), "{line}");
    }
    assert!(!summary.contains("| broken |"), "failed runs are left out");
    for f in [
        "compare_iterations.png",
        "compare_iterations.svg",
        "compare_prediction.png",
    ] {
        let p = out.join("report").join(f);
        assert!(
            std::fs::metadata(&p)
                .map(|m| m.len() > 1000)
                .unwrap_or(false),
            "{}",
            p.display()
        );
    }
    let svg = std::fs::read_to_string(out.join("report/compare_iterations.svg")).unwrap();
    assert!(svg.contains("mean ± σ, 2 runs"), "legend names the band");
    let commands = std::fs::read_to_string(out.join("commands.txt")).unwrap();
    assert_eq!(commands.lines().count(), 6);
}
