//! Black-box tests of the `flexstate` binary, run as a user would.
//!
//! Modules:
//! - `model`: `flexstate model` on the shipped examples (table and JSON), JSON input, and
//!   bad input that must fail with a message naming the field.

use std::path::PathBuf;
use std::process::{Command, Output};

fn flexstate(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_flexstate"))
        .args(args)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .expect("the flexstate binary runs")
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// A scratch file under the target directory, removed on drop.
struct Scratch(PathBuf);

impl Scratch {
    fn new(name: &str, text: &str) -> Self {
        let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR"));
        let path = dir.join(format!("{}-{name}", std::process::id()));
        std::fs::write(&path, text).expect("write scratch file");
        Self(path)
    }

    fn path(&self) -> &str {
        self.0.to_str().expect("utf-8 path")
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

mod model {
    use super::*;
    use serde_json::Value;

    fn numbers(v: &Value) -> Vec<f64> {
        v.as_array()
            .expect("array")
            .iter()
            .map(|x| x.as_f64().expect("number"))
            .collect()
    }

    #[test]
    fn table_lists_the_three_flashman_modes() {
        let o = flexstate(&["model", "examples/flashman.toml"]);
        assert!(o.status.success(), "{}", stderr(&o));
        let s = stdout(&o);
        assert!(s.contains("first beam mode"), "{s}");
        assert!(s.contains("drive mode (cart on belt)"), "{s}");
        assert!(s.contains("second beam mode"), "{s}");
        assert!(s.contains("56.85"), "damped second beam mode missing: {s}");
    }

    #[test]
    fn json_report_has_the_documented_fields_and_values() {
        let o = flexstate(&[
            "model",
            "examples/flashman.toml",
            "--json",
            "--sample-rate-hz",
            "1000",
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        let v: Value = serde_json::from_str(&stdout(&o)).expect("valid JSON");
        let f = numbers(&v["natural_frequencies_hz"]);
        for (got, want) in f.iter().zip([4.81, 23.44, 66.76]) {
            assert!((got / want - 1.0).abs() < 5e-3, "{f:?}");
        }
        let d = numbers(&v["damped_frequencies_hz"]);
        assert!((d[2] / 56.8 - 1.0).abs() < 5e-3, "{d:?}");
        assert_eq!(
            v["mode_labels"],
            serde_json::json!(["beam_1", "drive", "beam_2"])
        );
        assert_eq!(v["damping_ratios"].as_array().unwrap().len(), 3);
        let clamped = numbers(&v["clamped_frequencies_hz"]);
        assert!((clamped[1] / 66.63 - 1.0).abs() < 1e-3, "{clamped:?}");
        let ss = &v["state_space"];
        assert_eq!(ss["a"].as_array().unwrap().len(), 6);
        assert_eq!(ss["a"][0].as_array().unwrap().len(), 6);
        assert_eq!(ss["b"].as_array().unwrap().len(), 6);
        let outputs = ss["outputs"].as_array().unwrap();
        let ids: Vec<&str> = outputs
            .iter()
            .map(|o| o["sensor"].as_str().unwrap())
            .collect();
        assert_eq!(ids, vec!["cart", "mid", "tip"]);
        assert_eq!(outputs[2]["c"].as_array().unwrap().len(), 6);
        // Tip accelerometer feedthrough (reference vectors: 393.926 m/s² per m of belt).
        let d_tip = outputs[2]["d"].as_f64().unwrap();
        assert!((d_tip / 393.926_486 - 1.0).abs() < 1e-6, "{d_tip}");
        assert_eq!(v["discrete"]["ad"].as_array().unwrap().len(), 6);
        assert_eq!(v["discrete"]["sample_rate_hz"].as_f64(), Some(1000.0));
    }

    #[test]
    fn json_robot_files_are_accepted() {
        let json = r#"{
            "name": "bench arm", "kind": "rotary",
            "link": {"length_m": 0.6, "area_m2": 1.2e-4, "area_moment_m4": 3.6e-10,
                     "youngs_modulus_pa": 7e10, "density_kg_m3": 2700, "structural_damping_s": 0.0},
            "tip": {"mass_kg": 0.05},
            "hub": {"inertia_kg_m2": 0.002, "damping_n_m_s_rad": 0.0, "input": "torque"},
            "basis": {"modes": 3},
            "sensors": [{"id": "a1", "kind": "accelerometer", "location_m": 0.6}]
        }"#;
        let f = Scratch::new("arm.json", json);
        let o = flexstate(&["model", f.path(), "--json"]);
        assert!(o.status.success(), "{}", stderr(&o));
        let v: Value = serde_json::from_str(&stdout(&o)).unwrap();
        assert_eq!(
            v["mode_labels"],
            serde_json::json!(["rigid_body", "beam_1", "beam_2", "beam_3"])
        );
        assert!(v["damping_ratios"][0].is_null());
        assert_eq!(v["natural_frequencies_hz"][0].as_f64(), Some(0.0));
    }

    #[test]
    fn rotary_example_runs() {
        let o = flexstate(&["model", "examples/rotary.toml"]);
        assert!(o.status.success(), "{}", stderr(&o));
        assert!(stdout(&o).contains("drive mode (hub on joint)"));
    }

    #[test]
    fn bad_values_fail_with_the_field_and_range() {
        let text = std::fs::read_to_string(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/examples/flashman.toml"
        ))
        .unwrap();
        for (from, to, expect) in [
            (
                "thickness_m = 0.00317",
                "thickness_m = -0.00317",
                "link.thickness_m",
            ),
            ("modes = 2", "modes = 7", "basis.modes"),
            (
                "location_m = 0.42",
                "location_m = 0.5",
                "sensors[2].location_m",
            ),
            (
                "sweep_limit_hz = 1000.0",
                "sweep_limit_hz = 10.0",
                "sweep_limit_hz",
            ),
            ("kind = \"gantry\"", "kind = \"crane\"", "crane"),
        ] {
            assert!(text.contains(from), "{from}");
            let f = Scratch::new("bad.toml", &text.replace(from, to));
            let o = flexstate(&["model", f.path()]);
            assert!(!o.status.success(), "{to} was accepted");
            let e = stderr(&o);
            assert!(e.contains(expect), "{to}: {e}");
            assert!(!e.contains("panicked"), "{to}: {e}");
        }
    }

    #[test]
    fn missing_and_malformed_files_are_reported() {
        let o = flexstate(&["model", "examples/does-not-exist.toml"]);
        assert!(!o.status.success());
        assert!(stderr(&o).contains("cannot read"), "{}", stderr(&o));
        let f = Scratch::new("broken.toml", "name = \"x\"\n[link\n");
        let o = flexstate(&["model", f.path()]);
        assert!(!o.status.success());
        assert!(stderr(&o).contains("cannot parse TOML"), "{}", stderr(&o));
    }
}
