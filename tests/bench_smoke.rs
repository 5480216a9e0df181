//! `mbmpc bench`: the report has every planner of both tasks with finite, positive
//! timings and the FLOP counts the shapes imply, roofline fractions against the scan (two
//! threads) or the interleaved rounds (one thread); `--json` prints one JSON object.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use mbmpc::bench::{run, BenchOptions};

#[test]
fn report_covers_every_planner_with_exact_flops() {
    let opts = BenchOptions {
        threads: 2,
        plans: 3,
        warmup: 1,
        ..BenchOptions::default()
    };
    let r = run(&opts).expect("bench");
    assert_eq!(r.planners.len(), 6);
    assert_eq!(r.roofline.len(), 2);
    assert!(r
        .roofline
        .iter()
        .all(|x| x.gflops.is_finite() && x.gflops > 0.0));
    for p in &r.planners {
        assert!(p.median_ms > 0.0 && p.p90_ms >= p.median_ms, "{p:?}");
        assert!(p.gflops.is_finite() && p.roofline_fraction > 0.0, "{p:?}");
        // Two threads: the fraction is against the task's scan.
        let scan = r.roofline.iter().find(|x| x.task == p.task).expect("task");
        assert_eq!(p.roofline_gflops, scan.gflops, "{p:?}");
        // And a speed-up over the same planner on one thread, timed alongside.
        let x = p.speedup_vs_one_thread.expect("speed-up with two threads");
        assert!(x.is_finite() && x > 0.0, "{p:?}");
    }
    // One thread: against product rounds interleaved with the plans.
    let one = run(&BenchOptions {
        threads: 1,
        plans: 4,
        warmup: 1,
        only: Some("insertion/random".into()),
        ..BenchOptions::default()
    })
    .expect("bench");
    assert_eq!(one.planners.len(), 1);
    let p = &one.planners[0];
    assert_eq!(p.speedup_vs_one_thread, None, "{p:?}");
    assert!(
        p.roofline_gflops.is_finite() && p.roofline_gflops > 0.0 && p.roofline_fraction > 0.0,
        "{p:?}"
    );
    let implied = p.gflops / p.roofline_gflops;
    assert!(
        p.roofline_fraction > 0.2 * implied && p.roofline_fraction < 5.0 * implied,
        "fraction {} far from rate / roofline {implied}",
        p.roofline_fraction
    );
    let flops = |task: &str, planner: &str| {
        r.planners
            .iter()
            .find(|p| p.task == task && p.planner == planner)
            .map(|p| p.flops_per_plan)
    };
    // 2 · (39·64 + 64·32) = 9088 FLOPs per row; the insertion configs' 9 refinement
    // steps count forward and back once each, and once more for the starting point, for
    // each of the 4 refined candidates (random shooting's 4 cheapest draws, CEM's final
    // mean and 3 cheapest elites).
    assert_eq!(
        flops("insertion", "random_shooting"),
        Some(9088.0 * (2000.0 + 4.0 * 2.0 * 10.0) * 10.0)
    );
    assert_eq!(
        flops("insertion", "cem"),
        Some(9088.0 * (4.0 * 200.0 + 1.0 + 4.0 * 2.0 * 10.0) * 10.0)
    );
    assert_eq!(flops("insertion", "gradient"), Some(9088.0 * 19.0 * 10.0));
    // 2 · (5·32 + 32·4) = 576.
    assert_eq!(
        flops("cartpole", "random_shooting"),
        Some(576.0 * 20.0 * 8.0)
    );
    let table = mbmpc::bench::format_table(&r);
    assert!(table.contains("random_shooting") && table.contains("roofline"));

    // Over an ensemble, each plan scores its candidates under every member.
    let two = run(&BenchOptions {
        threads: 1,
        plans: 2,
        warmup: 1,
        only: Some("insertion/cem".into()),
        ensemble: 2,
    })
    .expect("bench");
    assert_eq!(two.planners.len(), 1);
    assert_eq!(
        two.planners[0].flops_per_plan,
        2.0 * 9088.0 * (4.0 * 200.0 + 1.0 + 4.0 * 2.0 * 10.0) * 10.0
    );
    assert!(two.planners[0].median_ms > 0.0);
    assert!(mbmpc::bench::format_table(&two).contains("an ensemble of 2 models"));
}

#[test]
fn json_flag_prints_one_object() {
    let mut child = Command::new(env!("CARGO_BIN_EXE_mbmpc"))
        .args(["bench", "--json", "--plans", "2"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn mbmpc bench");
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        match child.try_wait().expect("wait") {
            Some(_) => break,
            None if Instant::now() > deadline => {
                let _ = child.kill();
                let _ = child.wait();
                panic!("mbmpc bench did not finish in 120 s");
            }
            None => std::thread::sleep(Duration::from_millis(50)),
        }
    }
    let out = child.wait_with_output().expect("output");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON object");
    assert_eq!(v["threads"], 1);
    assert_eq!(v["plans"], 2);
    assert_eq!(v["planners"].as_array().map(Vec::len), Some(6));
    assert!(v["planners"][0]["median_ms"]
        .as_f64()
        .is_some_and(|t| t > 0.0));
}
