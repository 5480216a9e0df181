//! The FMU files as the standard lays them out: modelDescription.xml at the root, the
//! binary under binaries/linux64 (2.0) or binaries/x86_64-linux (3.0) named after the
//! model identifier, its runpath `$ORIGIN` and every non-system library it needs beside
//! it (libmujoco), and resources/ holding the config, the MJCF, the manifest and (for the
//! controller) the model file. The packager refuses what it cannot package.

mod common;
#[path = "fmu/fixture.rs"]
mod fixture;

use std::process::Command;

use fixture::{config, fixture, library};
use mbmpc::fmu::package::elf;

const SYSTEM: [&str; 7] = [
    "libc.so.6",
    "libm.so.6",
    "libgcc_s.so.1",
    "ld-linux-x86-64.so.2",
    "libdl.so.2",
    "libpthread.so.0",
    "librt.so.1",
];

#[test]
fn fmus_are_laid_out_as_the_standard_says_and_carry_their_libraries() {
    let f = fixture(&common::unique_lcm_url());
    for (kind, id) in [
        ("controller", "mbmpc_cartpole_controller"),
        ("plant", "mbmpc_cartpole_plant"),
    ] {
        for (fmi, platform) in [(2, "linux64"), (3, "x86_64-linux")] {
            let fmu = f.fmu(kind, fmi);
            let dir = tempfile::tempdir().unwrap();
            let st = Command::new("python3")
                .args(["-m", "zipfile", "-e"])
                .arg(&fmu)
                .arg(dir.path())
                .status()
                .unwrap();
            assert!(st.success());
            let root = dir.path();
            let md = std::fs::read_to_string(root.join("modelDescription.xml")).unwrap();
            assert!(md.contains(&format!("fmiVersion=\"{fmi}.0\"")));
            assert!(md.contains(&format!("modelIdentifier=\"{id}\"")));
            for r in ["config.toml", "cartpole.xml", "mbmpc-fmu.json"] {
                assert!(
                    root.join("resources").join(r).exists(),
                    "{kind} {fmi}: resources/{r}"
                );
            }
            assert_eq!(
                root.join("resources/model.json").exists(),
                kind == "controller"
            );
            let bin = root.join("binaries").join(platform);
            let so = std::fs::read(bin.join(format!("{id}.so"))).unwrap();
            let d = elf::dynamic(&so).unwrap();
            assert_eq!(d.runpath.as_ref().map(|r| r.2.as_str()), Some("$ORIGIN"));
            for needed in &d.needed {
                assert!(
                    SYSTEM.contains(&needed.as_str()) || bin.join(needed).exists(),
                    "{kind} {fmi}: {needed} neither a system library nor in the FMU"
                );
            }
            assert!(d.needed.iter().any(|n| n.starts_with("libmujoco")));
            // The loader resolves libmujoco inside the FMU with an empty environment.
            let out = Command::new("ldd")
                .arg(bin.join(format!("{id}.so")))
                .env_clear()
                .output()
                .unwrap();
            let text = String::from_utf8_lossy(&out.stdout);
            assert!(!text.contains("not found"), "{text}");
            let mj = text
                .lines()
                .find(|l| l.contains("libmujoco"))
                .unwrap_or_default();
            assert!(mj.contains(bin.to_str().unwrap()), "{mj}");
        }
    }
}

#[test]
fn packager_refuses_a_model_of_another_shape_and_a_bad_fmi_version() {
    let f = fixture(&common::unique_lcm_url());
    let lib = library();
    let run = |args: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_mbmpc"))
            .args(args)
            .output()
            .unwrap()
    };
    let out = f.dir.join("bad.fmu");
    let o = run(&[
        "fmu",
        "plant",
        "--config",
        config().to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--fmi",
        "4",
        "--library",
        lib.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--fmi 4"));
    // A model for 3 states, not the cart-pole's 4.
    let mut t = mbmpc::model::Transitions::new(3, 1);
    for i in 0..50 {
        let v = i as f32 * 0.01;
        t.push(&[v, -v, 0.5], &[v], &[v, -v, 0.5 + v], 1).unwrap();
    }
    let cfg = mbmpc::model::TrainConfig {
        epochs: 2,
        ..Default::default()
    };
    let (model, report) = mbmpc::model::train(&t, &cfg, 1).unwrap();
    let wrong = f.dir.join("wrong-shape.json");
    mbmpc::model::save(
        &wrong,
        &model,
        &mbmpc::model::ModelMeta::new(&report, 1, 1, &cfg),
    )
    .unwrap();
    let o = run(&[
        "fmu",
        "controller",
        "--model",
        wrong.to_str().unwrap(),
        "--config",
        config().to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--library",
        lib.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(!out.exists());
}
