//! docs/target.schema.json describes the target format: every shipped target is valid,
//! and every target the tool rejects for a rule JSON Schema can express is rejected by
//! the schema too.

mod common;

use common::*;

fn validator() -> jsonschema::Validator {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/target.schema.json");
    let schema: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    jsonschema::draft202012::new(&schema).expect("the schema is valid draft 2020-12")
}

#[test]
fn every_shipped_target_is_valid() {
    let v = validator();
    // targets/ and its subfolders (the scale and connectivity examples).
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("targets");
    let mut files = target_files();
    for sub in ["scale", "connectivity"] {
        for e in std::fs::read_dir(root.join(sub)).unwrap() {
            let p = e.unwrap().path();
            if p.extension().is_some_and(|x| x == "json") {
                files.push(p);
            }
        }
    }
    for file in files {
        let doc: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&file).unwrap()).unwrap();
        let errors: Vec<String> = v.iter_errors(&doc).map(|e| e.to_string()).collect();
        assert!(errors.is_empty(), "{}: {errors:?}", file.display());
    }
}

const BASE: &str = r#""dim": 2, "c": 1, "metric": "l2""#;

#[test]
fn what_the_tool_rejects_the_schema_rejects() {
    let v = validator();
    let cases = [
        format!("{{{BASE}, \"eigenvalues\": [0.5, -0.5], \"x\": 1}}"),
        r#"{"c": 1, "metric": "l2", "eigenvalues": [0.5, -0.5]}"#.to_string(),
        r#"{"dim": 4, "c": 1, "metric": "l2", "eigenvalues": [0.5, -0.5]}"#.to_string(),
        r#"{"dim": 2, "c": 0, "metric": "l2", "eigenvalues": [0.5, -0.5]}"#.to_string(),
        r#"{"dim": 2, "c": -1, "metric": "l2", "eigenvalues": [0.5, -0.5]}"#.to_string(),
        r#"{"dim": 2, "c": 1, "metric": "l3", "eigenvalues": [0.5, -0.5]}"#.to_string(),
        r#"{"dim": 2.5, "c": 1, "metric": "l2", "eigenvalues": [0.5, -0.5]}"#.to_string(),
        format!("{{{BASE}}}"),
        format!("{{{BASE}, \"eigenvalues\": [0.5, -0.5], \"moments\": [0, 1], \"n\": 2}}"),
        format!("{{{BASE}, \"moments\": [0, 1]}}"),
        format!("{{{BASE}, \"moments\": [], \"n\": 2}}"),
        format!("{{{BASE}, \"eigenvalues\": [0.5]}}"),
        format!("{{{BASE}, \"eigenvalues\": [0.5, \"x\"]}}"),
        format!("{{{BASE}, \"formation\": [[0, 0], [1]]}}"),
        format!("{{{BASE}, \"formation\": [[0, 0, 0], [1, 0, 0]]}}"),
        format!("{{{BASE}, \"formation\": [[0, 0]]}}"),
        format!("{{{BASE}, \"eigenvalues\": [0.5, -0.5], \"spacing\": -1}}"),
        format!(
            "{{{BASE}, \"eigenvalues\": [0.5, -0.5], \"workspace\": {{\"min\": [0, 0], \"max\": [1]}}}}"
        ),
        format!("{{{BASE}, \"eigenvalues\": [0.5, -0.5], \"workspace\": {{\"min\": [0, 0]}}}}"),
        format!(
            "{{{BASE}, \"eigenvalues\": [0.5, -0.5], \"workspace\": {{\"min\": [0, 0], \"max\": [1, 1], \"z\": 0}}}}"
        ),
        format!("{{{BASE}, \"eigenvalues\": [0.5, -0.5], \"tolerance\": -0.1}}"),
        format!("{{{BASE}, \"formation\": [[0, 0], [1, 0]], \"tolerance\": 0.1}}"),
        format!("{{{BASE}, \"eigenvalues\": [0.5, -0.5], \"moments_to_match\": 0}}"),
        format!("{{{BASE}, \"moments\": [0, 1], \"n\": 1}}"),
        format!("{{{BASE}, \"moments\": [0, 1], \"n\": 1000000}}"),
        format!("{{{BASE}, \"name\": 3, \"eigenvalues\": [0.5, -0.5]}}"),
        format!("{{{BASE}, \"matrix\": \"incidence\", \"eigenvalues\": [0, 1]}}"),
        format!("{{{BASE}, \"objective\": \"max_algebraic_connectivity\", \"spacing\": 1}}"),
        format!("{{{BASE}, \"objective\": \"max_algebraic_connectivity\", \"n\": 7}}"),
        format!(
            "{{{BASE}, \"objective\": \"max_algebraic_connectivity\", \"n\": 7, \"spacing\": 0}}"
        ),
        format!(
            "{{{BASE}, \"objective\": \"max_algebraic_connectivity\", \"n\": 7, \"spacing\": 1, \"matrix\": \"adjacency\"}}"
        ),
        format!(
            "{{{BASE}, \"objective\": \"max_algebraic_connectivity\", \"n\": 2, \"spacing\": 1, \"eigenvalues\": [0, 1]}}"
        ),
        format!(
            "{{{BASE}, \"objective\": \"max_algebraic_connectivity\", \"n\": 7, \"spacing\": 1, \"tolerance\": 0.1}}"
        ),
        format!("{{{BASE}, \"objective\": \"max_fun\", \"n\": 7, \"spacing\": 1}}"),
    ];
    let dir = tempfile::tempdir().unwrap();
    for (k, text) in cases.iter().enumerate() {
        let doc: serde_json::Value = serde_json::from_str(text).unwrap();
        assert!(!v.is_valid(&doc), "the schema accepts case {k}: {text}");
        let f = dir.path().join(format!("case{k}.json"));
        std::fs::write(&f, text).unwrap();
        let out = run(&["check", f.to_str().unwrap()]);
        assert_eq!(
            out.status.code(),
            Some(2),
            "the tool accepts case {k}: {text}"
        );
    }
}

#[test]
fn rules_beyond_json_schema_are_left_to_the_tool() {
    // Valid by the schema, rejected by the tool on load (docs/target.schema.json says
    // which rules these are).
    let v = validator();
    let cases = [
        format!("{{{BASE}, \"eigenvalues\": [0.5, -0.5], \"n\": 3}}"),
        format!("{{{BASE}, \"moments\": [0, 1, 0], \"n\": 2}}"),
        format!("{{{BASE}, \"formation\": [[0, 0], [0, 0]]}}"),
        format!(
            "{{{BASE}, \"eigenvalues\": [0.5, -0.5], \"workspace\": {{\"min\": [0, 2], \"max\": [1, 1]}}}}"
        ),
        format!("{{{BASE}, \"eigenvalues\": [0.5, -0.5], \"moments_to_match\": 3}}"),
    ];
    let dir = tempfile::tempdir().unwrap();
    for (k, text) in cases.iter().enumerate() {
        let doc: serde_json::Value = serde_json::from_str(text).unwrap();
        assert!(v.is_valid(&doc), "case {k}: {text}");
        let f = dir.path().join(format!("rule{k}.json"));
        std::fs::write(&f, text).unwrap();
        assert_eq!(
            run(&["check", f.to_str().unwrap()]).status.code(),
            Some(2),
            "{text}"
        );
    }
}
