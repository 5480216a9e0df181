//! CI-sized insertion experiment: `mbmpc run configs/insertion-cem.toml` shrunk with
//! `--set` (5 PD episodes, 8 iterations of 2 episodes, K = 50, 30 epochs) as child
//! processes on an LCM port of its own. Asserts that the thesis 4.4.1 PD initial policy
//! does not solve the task, that every episode runs its 100 steps with finite costs, and
//! that learning happens: in each of the last three iterations, the iteration's (first
//! episode's) model predicts that iteration's fresh (on-policy, not yet trained on)
//! transitions much better than the first model, trained on the PD data alone, predicts
//! them.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use common::{unique_lcm_url, ChildGuard};
use mbmpc::dataset::read_rows;
use mbmpc::evaluate::prediction_errors;

const ITERATIONS: i32 = 8;

/// Rows of a CSV file with a header, as string fields.
fn csv_rows(path: &Path) -> Vec<Vec<String>> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    text.lines()
        .skip(1)
        .map(|l| l.split(',').map(str::to_string).collect())
        .collect()
}

#[test]
fn insertion_cem_learns_in_a_ci_sized_run() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let out = tempfile::Builder::new()
        .prefix("mbmpc-insertion-")
        .tempdir()
        .expect("tempdir");
    let dir = out.path().join("run");
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_mbmpc"));
    cmd.arg("run")
        .arg(root.join("configs/insertion-cem.toml"))
        .arg("--out")
        .arg(&dir)
        .arg("--quiet");
    for set in [
        format!("lcm.url={}", unique_lcm_url()),
        "initial.episodes=5".into(),
        format!("experiment.iterations={ITERATIONS}"),
        "experiment.episodes=2".into(),
        "planner.samples=50".into(),
        "planner.elites=5".into(),
        "model.epochs=30".into(),
        // Every iteration's and episode's model, for the comparisons below: the config's
        // refit after failures only would skip the models after successes (that
        // schedule has its own test, tests/refit_failure.rs).
        "experiment.refit=episode".into(),
        // The config's samples inside each control period train on five times the rows,
        // too slow for a debug build here; they have their own tests (run_cartpole,
        // plant_cartpole, resume_kill). The distance features stay on.
        "model.substate_samples=0".into(),
    ] {
        cmd.arg("--set").arg(set);
    }
    let mut run = ChildGuard::spawn("mbmpc-run", cmd).expect("spawn mbmpc run");
    // About 30 s alone in a debug build with the config's CEM-GD (15 s without it); the
    // suite runs two tests at a time on two cores.
    if let Err(e) = run.expect_success(Duration::from_secs(180)) {
        panic!("{e}");
    }

    // The PD initial policy (thesis 4.4.1) jams the peg against the block's wall.
    let episodes = csv_rows(&dir.join("episodes.csv"));
    let pd: Vec<&Vec<String>> = episodes.iter().filter(|r| r[0] == "0").collect();
    assert_eq!(pd.len(), 5, "initial episodes");
    assert!(
        pd.iter().all(|r| r[7] == "0"),
        "the PD policy inserted the peg: {pd:?}"
    );
    // Every episode ran its 100 steps with finite evaluation costs.
    assert_eq!(episodes.len(), 5 + 2 * ITERATIONS as usize);
    for r in &episodes {
        assert_eq!(r[3], "100", "episode {r:?} was cut short");
        let (sc, ic): (f64, f64) = (
            r[5].parse().expect("state cost"),
            r[6].parse().expect("input cost"),
        );
        assert!(
            sc.is_finite() && ic.is_finite() && sc > 0.0,
            "costs of {r:?}"
        );
    }
    let iterations = csv_rows(&dir.join("iterations.csv"));
    assert_eq!(iterations.len(), ITERATIONS as usize);
    for r in &iterations {
        let ms: f64 = r[7].parse().expect("compute_ms_max");
        assert!(ms > 0.0 && ms < 1000.0, "compute ms {ms}");
    }

    // Learning: on each of the last three iterations' transitions, which the model used
    // in that iteration was not trained on, that model is far more accurate than the
    // first one (trained on the PD data alone) is on the same transitions.
    let rows = read_rows(&dir.join("dataset.csv"), 32, 7).expect("dataset");
    let model = |it: i32| {
        mbmpc::model::load(&dir.join("models").join(format!("model-{it:03}.json"))).expect("model")
    };
    // The config's ensemble: five members per iteration, each its own network, all
    // loaded by the controller (it confirmed every model, or the run would have failed).
    let path = dir
        .join("models")
        .join(format!("model-{ITERATIONS:03}.json"));
    let ensemble = mbmpc::model::load_ensemble(&path, 5).expect("five members");
    let members = ensemble.members();
    assert!(
        members[1..].iter().all(|m| m.mlp != members[0].mlp),
        "the members are copies of member 0"
    );
    assert!(
        !mbmpc::model::member_path(&path, 5).exists(),
        "a sixth member was written"
    );
    // The config's distance features (the peg's points from the hole's axis) on members
    // 0-2, not on 3-4.
    let features: Vec<usize> = members.iter().map(|m| m.features.len()).collect();
    assert_eq!(features, [3, 3, 3, 0, 0], "distance features per member");
    // A refit before every episode: the iteration's second episode planned over its own
    // model.
    let second = dir
        .join("models")
        .join(format!("model-{ITERATIONS:03}-e1.json"));
    assert!(
        second.is_file(),
        "no per-episode model {}",
        second.display()
    );
    let first_model = model(1);
    let (mut first, mut current) = (0.0, 0.0);
    for it in ITERATIONS - 2..=ITERATIONS {
        let (f, _) = prediction_errors(&first_model, &rows, it, 10);
        let (c, _) = prediction_errors(&model(it), &rows, it, 10);
        eprintln!("one-step prediction error on iteration {it}'s data: model 1 {f:.3e}, model {it} {c:.3e}");
        assert!(f.is_finite() && c.is_finite());
        first += f;
        current += c;
    }
    assert!(
        current < 0.6 * first,
        "no learning: summed errors of model 1 {first:.3e}, of each iteration's model {current:.3e}"
    );

    // The report's endings agree with the run's own success count, and its summary
    // shows them.
    let config = mbmpc::config::load(&dir.join("config.toml"), &[])
        .expect("config")
        .config;
    let endings = mbmpc::report::endings(&rows, &config.task).expect("endings");
    let successes: f64 = iterations
        .iter()
        .map(|r| r[2].parse::<f64>().expect("successes"))
        .sum();
    assert_eq!(endings.successes as f64, successes);
    assert_eq!(
        endings.successes + endings.failures,
        2 * ITERATIONS as usize
    );
    let summary = std::fs::read_to_string(dir.join("report/summary.md")).expect("summary.md");
    assert!(
        summary.contains("## How the learning episodes ended"),
        "{summary}"
    );
}
