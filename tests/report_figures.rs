//! `mbmpc report`: a cart-pole run's report (made at the end of `mbmpc run`) has every
//! figure as PNG and SVG with labelled axes and a summary whose numbers are the run's;
//! a three-method comparison overlays the methods and tabulates each.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use common::{unique_lcm_url, ChildGuard};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn run(config: &str, out: &Path) {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_mbmpc"));
    cmd.arg("run")
        .arg(repo().join("configs").join(config))
        .arg("--out")
        .arg(out)
        .arg("--quiet");
    for s in [
        format!("lcm.url=\"{}\"", unique_lcm_url()),
        "experiment.iterations=2".into(),
        "experiment.episodes=2".into(),
        "initial.episodes=10".into(),
        "model.epochs=40".into(),
    ] {
        cmd.arg("--set").arg(s);
    }
    let mut c = ChildGuard::spawn("run", cmd).unwrap();
    c.expect_success(Duration::from_secs(180))
        .unwrap_or_else(|e| panic!("{e}"));
}

fn is_png(p: &Path) -> bool {
    std::fs::read(p).is_ok_and(|b| b.len() > 5000 && b.starts_with(b"\x89PNG\r\n\x1a\n"))
}

#[test]
fn run_report_and_three_method_comparison() {
    let dir = tempfile::tempdir().unwrap();
    let runs: Vec<PathBuf> = [
        "cartpole-shooting.toml",
        "cartpole-cem.toml",
        "cartpole-gradient.toml",
    ]
    .iter()
    .enumerate()
    .map(|(k, c)| {
        let out = dir.path().join(format!("run{k}"));
        run(c, &out);
        out
    })
    .collect();
    // The run's own report.
    let rep = runs[1].join("report");
    for stem in ["iterations", "prediction", "episodes"] {
        assert!(is_png(&rep.join(format!("{stem}.png"))), "{stem}.png");
        let svg = std::fs::read_to_string(rep.join(format!("{stem}.svg"))).unwrap();
        assert!(svg.starts_with("<svg"), "{stem}.svg");
    }
    let svg = std::fs::read_to_string(rep.join("iterations.svg")).unwrap();
    for label in ["iteration", "state cost (rad²)", "successful episodes (%)"] {
        assert!(svg.contains(label), "iterations.svg lacks {label:?}");
    }
    let svg = std::fs::read_to_string(rep.join("episodes.svg")).unwrap();
    for label in [
        "time (s)",
        "force on the cart (N)",
        "cart position (m)",
        "pole angle (rad)",
        "iteration 1, episode 0",
        "iteration 2, episode 0",
    ] {
        assert!(svg.contains(label), "episodes.svg lacks {label:?}");
    }
    let svg = std::fs::read_to_string(rep.join("prediction.svg")).unwrap();
    assert!(svg.contains("one step ahead") && svg.contains("mean squared error"));
    // summary.md: the final iteration's numbers are iterations.csv's.
    let summary = std::fs::read_to_string(rep.join("summary.md")).unwrap();
    let last: Vec<String> = std::fs::read_to_string(runs[1].join("iterations.csv"))
        .unwrap()
        .lines()
        .last()
        .unwrap()
        .split(',')
        .map(str::to_string)
        .collect();
    let cost: f64 = last[3].parse().unwrap();
    let ms: f64 = last[5].parse().unwrap();
    let final_row = summary
        .lines()
        .find(|l| l.starts_with("| cem | 1 | 2 |"))
        .unwrap_or_else(|| panic!("{summary}"));
    assert!(final_row.contains(&format!("{cost:.2e}")), "{final_row}");
    assert!(final_row.contains(&format!("{ms:.3}")), "{final_row}");
    assert!(
        final_row.contains(&format!("{} / 2", last[2])),
        "{final_row}"
    );
    // The run's learning curve: its successes per iteration, in order, and their total.
    let successes: Vec<String> = std::fs::read_to_string(runs[1].join("iterations.csv"))
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| l.split(',').nth(2).unwrap().to_string())
        .collect();
    let total: f64 = successes.iter().map(|v| v.parse::<f64>().unwrap()).sum();
    let curve = summary
        .lines()
        .find(|l| l.starts_with("| cem | ") && l.contains(" / 4 |"))
        .unwrap_or_else(|| panic!("no learning-curve row\n{summary}"));
    assert!(
        curve.contains(&format!("| {} | {total} / 4 |", successes.join(" "))),
        "{curve}"
    );

    // Three methods compared.
    let cmp = dir.path().join("cmp");
    let out = Command::new(env!("CARGO_BIN_EXE_mbmpc"))
        .arg("report")
        .args(&runs)
        .arg("--out")
        .arg(&cmp)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("Final iteration (thesis Table 4.1)"));
    for stem in ["compare_iterations", "compare_prediction"] {
        assert!(is_png(&cmp.join(format!("{stem}.png"))), "{stem}.png");
        let svg = std::fs::read_to_string(cmp.join(format!("{stem}.svg"))).unwrap();
        for m in ["random_shooting", "cem", "gradient"] {
            assert!(svg.contains(m), "{stem}.svg has no legend entry {m}");
        }
    }
    let summary = std::fs::read_to_string(cmp.join("summary.md")).unwrap();
    let sections: Vec<&str> = summary.split("\n## ").collect();
    let section = |title: &str| {
        sections
            .iter()
            .find(|s| s.starts_with(title))
            .unwrap_or_else(|| panic!("no section {title}\n{summary}"))
    };
    for title in [
        "Final iteration",
        "Best iteration",
        "Per iteration",
        "Successes per iteration, per run",
    ] {
        for m in ["random_shooting", "cem", "gradient"] {
            assert!(
                section(title).contains(&format!("\n| {m} | ")),
                "{title}: no row for {m}\n{summary}"
            );
        }
    }
}
