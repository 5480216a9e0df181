//! The four FMUs (controller and plant, FMI 2.0 and 3.0) under FMPy 0.3.32: validation,
//! simulate_fmu on the controller, a co-simulation that balances the cart-pole, two
//! plant instances in one process, state save -> restore in a fresh process, calls out
//! of order, and FMI 3.0's NULL resource path. FMI 2.0 runs unzip into a folder whose
//! name has a space, so FMPy hands over a percent-encoded file URI.

mod common;
#[path = "fmu/fixture.rs"]
mod fixture;

use fixture::{fixture, fmpy, Fixture};

fn fx() -> &'static Fixture {
    fixture(&common::unique_lcm_url())
}

fn s(p: &std::path::Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn all_four_fmus_validate() {
    let f = fx();
    let paths: Vec<_> = ["controller", "plant"]
        .iter()
        .flat_map(|k| [2, 3].map(|v| f.fmu(k, v)))
        .collect();
    let mut args = vec!["validate"];
    args.extend(paths.iter().map(|p| s(p)));
    let r = fmpy(&args, &f.dir);
    for p in &paths {
        let problems = &r[s(p)];
        assert_eq!(
            problems,
            &serde_json::json!([]),
            "{}: {problems}",
            p.display()
        );
    }
}

fn cosim(fmi: u8) {
    let f = fx();
    let r = fmpy(
        &[
            "cosim",
            s(&f.fmu("plant", fmi)),
            s(&f.fmu("controller", fmi)),
            "--steps",
            "100",
            "--seed",
            "11",
        ],
        &f.dir,
    );
    let actions = r["actions"].as_array().unwrap();
    assert_eq!(actions.len(), 100);
    for a in actions {
        let u = a[0].as_f64().unwrap();
        assert!(u.is_finite() && u.abs() <= 10.0, "action {u}");
    }
    assert_eq!(
        r["balanced"],
        serde_json::json!(true),
        "max |theta| {}",
        r["max_abs_theta"]
    );
    let theta = r["max_abs_theta"].as_f64().unwrap();
    assert!(theta < 0.2, "max |theta| {theta}");
    // The controller is not idle: it pushes the cart.
    assert!(actions.iter().any(|a| a[0].as_f64().unwrap().abs() > 0.1));
}

#[test]
fn fmi2_cosimulation_balances_100_steps() {
    cosim(2);
}

#[test]
fn fmi3_cosimulation_balances_100_steps() {
    cosim(3);
}

#[test]
fn simulate_fmu_holds_the_action_between_control_ticks() {
    let f = fx();
    for fmi in [2, 3] {
        let r = fmpy(&["simulate", s(&f.fmu("controller", fmi))], &f.dir);
        let u: Vec<f64> = r["u"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        // Communication step T/2: each action is computed at a tick and held one more step.
        assert!(u.len() >= 20, "{u:?}");
        assert!(u.iter().all(|x| x.is_finite() && x.abs() <= 10.0));
        for k in (1..u.len() - 1).step_by(2) {
            assert_eq!(
                u[k],
                u[k + 1],
                "held over the half period at sample {k}: {u:?}"
            );
        }
        assert!(u.windows(2).any(|w| w[0] != w[1]), "replans: {u:?}");
    }
}

#[test]
fn two_plant_instances_diverge_only_through_their_inputs() {
    let f = fx();
    for fmi in [2, 3] {
        let r = fmpy(&["two-plants", s(&f.fmu("plant", fmi))], &f.dir);
        assert_eq!(
            r["identical_while_inputs_equal"],
            serde_json::json!(true),
            "{r}"
        );
        assert_eq!(r["diverged_at"], serde_json::json!(10), "{r}");
    }
}

#[test]
fn plant_state_restores_in_a_fresh_process() {
    let f = fx();
    for fmi in [2, 3] {
        let state = f.dir.join(format!("state{fmi}.bin"));
        let saved = fmpy(
            &["save", s(&f.fmu("plant", fmi)), "--state", s(&state)],
            &f.dir,
        );
        assert_eq!(
            saved["rollback_same"],
            serde_json::json!(true),
            "rollback in process"
        );
        let t = saved["t"].as_str().unwrap().to_string();
        let restored = fmpy(
            &[
                "restore",
                s(&f.fmu("plant", fmi)),
                "--state",
                s(&state),
                "--t",
                &t,
            ],
            &f.dir,
        );
        assert_eq!(
            saved["after_bits"], restored["after_bits"],
            "FMI {fmi}: continues bit for bit"
        );
        assert_eq!(saved["after"].as_array().unwrap().len(), 10);
    }
}

#[test]
fn calls_out_of_order_are_errors_with_a_message() {
    let f = fx();
    for kind in ["plant", "controller"] {
        for fmi in [2, 3] {
            let r = fmpy(&["errors", s(&f.fmu(kind, fmi))], &f.dir);
            let res = r["results"].as_object().unwrap();
            for (call, outcome) in res {
                let outcome = outcome.as_str().unwrap();
                if call == "good_step" || call == "get_after_errors" {
                    assert_eq!(outcome, "ok", "{kind} FMI {fmi}: {call}");
                } else {
                    assert!(
                        outcome.contains("status 3"),
                        "{kind} FMI {fmi}: {call}: {outcome}"
                    );
                }
            }
            let log = r["log"].as_array().unwrap();
            assert_eq!(log.len(), 7, "one message per bad call: {log:?}");
            for entry in log {
                assert_eq!(entry[0], serde_json::json!(3));
                assert_eq!(entry[1], serde_json::json!("logStatusError"));
                assert!(
                    entry[2].as_str().unwrap().starts_with(&format!("fmi{fmi}")),
                    "{entry}"
                );
            }
        }
    }
}

#[test]
fn fmi3_null_resource_path_uses_the_resources_beside_the_library() {
    let f = fx();
    for kind in ["plant", "controller"] {
        let r = fmpy(&["null-resource", s(&f.fmu(kind, 3))], &f.dir);
        assert_eq!(r["instantiated"], serde_json::json!(true), "{kind}: {r}");
    }
}

/// FMPy's SSP support (FMI 2.0) connects the two FMUs by name from an SSD; its master is
/// Jacobi (each action reaches the plant one control period late) and the pole still
/// stays up for 100 steps.
#[test]
fn ssp_of_plant_and_controller_balances_under_simulate_ssp() {
    let f = fx();
    let r = fmpy(
        &[
            "ssp",
            s(&f.fmu("plant", 2)),
            s(&f.fmu("controller", 2)),
            "--steps",
            "100",
        ],
        &f.dir,
    );
    assert_eq!(r["steps"], serde_json::json!(100), "{r}");
    assert_eq!(r["balanced"], serde_json::json!(true), "{r}");
}

/// simulate_fmu on the controller FMU with the states of a recorded episode (iteration 3,
/// episode 0 of the fixture's `mbmpc run`, from its dataset.csv) as the input signal and
/// that episode's seed: the FMU gives the recorded actions, bit for bit.
#[test]
fn simulate_fmu_on_a_recorded_episode_reproduces_its_actions() {
    let f = fx();
    let seed = mbmpc::seeds::episode_seed(1, 3, 0).to_string();
    let dataset = f.dir.join("run/dataset.csv");
    for fmi in [2, 3] {
        let r = fmpy(
            &[
                "replay",
                s(&f.fmu("controller", fmi)),
                "--dataset",
                s(&dataset),
                "--iteration",
                "3",
                "--episode-seed",
                &seed,
            ],
            &f.dir,
        );
        assert_eq!(r["n"], serde_json::json!(100), "a full recorded episode");
        let fmu = r["fmu_bits"].as_array().unwrap();
        assert_eq!(fmu.len(), 100);
        assert_eq!(
            r["fmu_bits"], r["recorded_bits"],
            "FMI {fmi}: {} vs {}",
            r["fmu"], r["recorded"]
        );
    }
}
