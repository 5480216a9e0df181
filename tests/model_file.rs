//! Model file: round trip, atomic write, content hash, and rejection of non-finite
//! weights, inconsistent shapes and task mismatches.

use mbmpc::model::{
    file_sha256, load, load_with_meta, save, train, ModelError, ModelMeta, TrainConfig, Transitions,
};

fn small_model() -> (mbmpc::model::DynamicsModel, ModelMeta) {
    let mut d = Transitions::new(3, 2);
    for i in 0..50 {
        let f = i as f32 / 50.0;
        d.push(
            &[f, -f, 0.5 * f],
            &[f * f, 1.0 - f],
            &[f + 0.1, -f, 0.4 * f],
            0,
        )
        .expect("row");
    }
    let cfg = TrainConfig {
        epochs: 3,
        hidden: vec![8, 4],
        ..TrainConfig::default()
    };
    let (model, report) = train(&d, &cfg, 9).expect("train");
    let meta = ModelMeta::new(&report, 2, 9, &cfg);
    (model, meta)
}

#[test]
fn round_trip_is_exact() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("model.json");
    let (model, meta) = small_model();
    save(&path, &model, &meta).expect("save");
    let (loaded, meta2) = load_with_meta(&path).expect("load");
    assert_eq!(loaded, model);
    assert_eq!(meta2, meta);
    assert_eq!(meta2.iteration, 2);
    assert!(meta2.created_utime > 1_600_000_000_000_000);
    loaded.validate(3, 2).expect("fits its task");
    // No temp file is left behind.
    let names: Vec<_> = std::fs::read_dir(dir.path())
        .expect("dir")
        .map(|e| e.expect("entry").file_name())
        .collect();
    assert_eq!(names.len(), 1, "{names:?}");

    let h1 = file_sha256(&path).expect("hash");
    assert_eq!(h1.len(), 64);
    assert!(h1.chars().all(|c| c.is_ascii_hexdigit()));
    save(&path, &model, &meta).expect("save again");
    assert_eq!(
        file_sha256(&path).expect("hash"),
        h1,
        "same content, same hash"
    );
    let text = std::fs::read_to_string(&path).expect("read");
    assert!(text.contains("\"format\": \"mbmpc-dynamics-model\""));
    assert!(text.contains("\"hidden\""));
}

#[test]
fn shape_mismatch_is_rejected() {
    let (model, _) = small_model();
    let err = model.validate(4, 2).expect_err("wrong state dim");
    assert!(matches!(err, ModelError::ShapeMismatch { .. }));
    assert!(err.to_string().contains("3/2"), "{err}");
}

#[test]
fn non_finite_and_inconsistent_files_are_rejected() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("model.json");
    let (mut model, meta) = small_model();
    save(&path, &model, &meta).expect("save");
    let text = std::fs::read_to_string(&path).expect("read");
    let mut v: serde_json::Value = serde_json::from_str(&text).expect("json");

    // A weight that overflows f32 parses as infinity and must be rejected.
    let mut bad = v.clone();
    bad["layers"][0]["weights"][0] = serde_json::json!(1e39);
    std::fs::write(&path, serde_json::to_string(&bad).expect("json")).expect("write");
    let err = load(&path).expect_err("non-finite");
    assert!(err.to_string().contains("non-finite"), "{err}");

    // A layer with a weight missing.
    let mut bad = v.clone();
    bad["layers"][1]["weights"]
        .as_array_mut()
        .expect("array")
        .pop();
    std::fs::write(&path, serde_json::to_string(&bad).expect("json")).expect("write");
    let err = load(&path).expect_err("shape");
    assert!(err.to_string().contains("layer 1"), "{err}");

    // A state dimension that disagrees with the network.
    v["state_dim"] = serde_json::json!(5);
    std::fs::write(&path, serde_json::to_string(&v).expect("json")).expect("write");
    assert!(load(&path).is_err());

    // Not JSON at all.
    std::fs::write(&path, "hello").expect("write");
    assert!(matches!(load(&path), Err(ModelError::Json { .. })));

    // Saving a non-finite model is refused.
    model.mlp.layers[0].bias[0] = f32::NAN;
    assert!(save(&path, &model, &meta).is_err());
    assert!(load(&dir.path().join("missing.json")).is_err());
}

/// An ensemble's members live beside the model file as `<stem>.m<i>.json`; loading one
/// with a member missing names that member's file.
#[test]
fn ensemble_members_load_from_their_files() {
    use mbmpc::model::{load_ensemble, member_path};
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("model-007.json");
    assert_eq!(member_path(&path, 0), path);
    assert_eq!(member_path(&path, 2), dir.path().join("model-007.m2.json"));
    let (model, meta) = small_model();
    save(&path, &model, &meta).expect("save");
    save(&member_path(&path, 1), &model, &meta).expect("save member 1");
    let two = load_ensemble(&path, 2).expect("two members");
    assert_eq!(two.members().len(), 2);
    assert_eq!(two.members()[1], model);
    two.validate(3, 2).expect("fits its task");
    let err = load_ensemble(&path, 3).expect_err("member 2 is missing");
    assert!(err.to_string().contains("model-007.m2.json"), "{err}");
}
