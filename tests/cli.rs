//! Black-box tests of the `flexstate` binary, run as a user would.
//!
//! Modules:
//! - `model`: `flexstate model` on the shipped examples (table and JSON), JSON input, and
//!   bad input that must fail with a message naming the field;
//! - `placement`: `flexstate placement` reproducing Table 5 and §4.6 from the command line,
//!   the plot, and bad requests;
//! - `simulate`: the shipped §5.5.2 and closed-loop scenarios, JSON, CSV and bad scenarios,
//!   and the imported modal, chain and state-space robots' scenarios;
//! - `design`: gains, eigenvalues and residuals a script can check, and the stability map;
//! - `state_space`: a user's own linear model through `model`, `design` and `placement`
//!   (among its outputs), reproducing thesis eq. 225–229, and the flags that refuse it;
//! - `modal`: FLASHMan exported with `model --export-modal` and read back: the same model
//!   and design to 1e-9; placement at its stations;
//! - `chain`: the two-link example through `model`, `placement` and `design`, and bad
//!   chain files.

mod common;

use std::path::PathBuf;
use std::process::Output;

use common::{assert_close, flexstate};

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// The JSON a successful command prints.
fn json(args: &[&str]) -> serde_json::Value {
    let o = flexstate(args);
    assert!(o.status.success(), "{args:?}: {}", stderr(&o));
    serde_json::from_str(&stdout(&o)).expect("a JSON report")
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

mod placement {
    use super::*;
    use serde_json::Value;

    const TABLE3: &str = "examples/flashman-table3.toml";

    fn f(v: &Value) -> f64 {
        v.as_f64().expect("number")
    }

    #[test]
    fn quality_placement_reproduces_table5() {
        let v = json(&["placement", TABLE3, "--json", "--seed", "5"]);
        assert!(
            (f(&v["best_position_m"]) - 0.4122).abs() < 1e-3,
            "{}",
            v["best_position_m"]
        );
        assert!((f(&v["dense_sweep"]["best_position_m"]) - 0.4122).abs() < 1e-3);
        assert!(f(&v["agreement_m"]) < 1e-3);
        let phys: Vec<f64> = v["per_state_best_m"]["physical"]
            .as_array()
            .unwrap()
            .iter()
            .map(f)
            .collect();
        assert!(
            phys[0] > 0.419 && phys[1] < 1e-3 && (phys[2] - 0.2388).abs() < 2e-3,
            "{phys:?}"
        );
        let thesis: Vec<f64> = v["per_state_best_m"]["thesis"]
            .as_array()
            .unwrap()
            .iter()
            .map(f)
            .collect();
        assert!((thesis[4] - 0.0098).abs() < 2e-3, "{thesis:?}");
        let ga = &v["ga"];
        let gens = ga["generations_run"].as_u64().unwrap() as usize;
        assert_eq!(ga["best_per_generation"].as_array().unwrap().len(), gens);
        assert!(v.get("sweep").is_none(), "no sweep unless asked");
        assert_eq!(
            v["ellipsoid_at_best"]["singular_values"]
                .as_array()
                .unwrap()
                .len(),
            6
        );
    }

    #[test]
    fn robust_placement_moves_outboard_and_says_how_much_it_keeps() {
        let v = json(&[
            "placement",
            TABLE3,
            "--json",
            "--fitness",
            "robust-quality",
            "--payloads",
            "0.131..0.431:31",
        ]);
        let best = f(&v["best_position_m"]);
        assert!((best - 0.413).abs() < 1e-3, "{best}");
        let r = &v["robust"];
        assert_eq!(r["payloads_kg"].as_array().unwrap().len(), 31);
        let worst = |a: &Value| {
            a.as_array()
                .unwrap()
                .iter()
                .map(f)
                .fold(f64::INFINITY, f64::min)
        };
        assert!(worst(&r["quality_at_best"]) > 10.0 * worst(&r["quality_at_nominal_optimum"]));
        assert!(f(&r["nominal_optimum_m"]) < best);
    }

    #[test]
    fn sweep_and_plot_are_written_when_asked() {
        let svg = PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
            .join(format!("{}-placement.svg", std::process::id()));
        let svg_arg = svg.to_str().unwrap().to_owned();
        let v = json(&[
            "placement",
            TABLE3,
            "--json",
            "--sweep-points",
            "101",
            "--svg",
            &svg_arg,
        ]);
        let sweep = &v["sweep"];
        assert_eq!(sweep["positions_m"].as_array().unwrap().len(), 101);
        assert_eq!(sweep["quality"].as_array().unwrap().len(), 101);
        assert_eq!(sweep["per_state_physical"].as_array().unwrap().len(), 6);
        assert_eq!(sweep["observer_gain_abs"].as_array().unwrap().len(), 6);
        let text = std::fs::read_to_string(&svg).expect("svg written");
        let _ = std::fs::remove_file(&svg);
        assert!(text.starts_with("<svg"), "not an SVG");
        for label in [
            "sensor location along the link (m)",
            "observation quality",
            "σ1",
        ] {
            assert!(text.contains(label), "missing {label}");
        }
    }

    #[test]
    fn strain_gauge_with_the_cart_encoder_goes_to_the_root() {
        // §4.4 Figures 30–31: with the cart position fixed, the strain gauge's best place is
        // the beginning of the link.
        let v = json(&[
            "placement",
            TABLE3,
            "--json",
            "--kind",
            "strain",
            "--fixed",
            "cart",
        ]);
        assert!(f(&v["best_position_m"]) < 0.02, "{}", v["best_position_m"]);
        assert_eq!(v["fixed"], serde_json::json!(["cart"]));
    }

    #[test]
    fn two_sensors_beat_one() {
        let one = json(&["placement", TABLE3, "--json"]);
        let two = json(&["placement", TABLE3, "--json", "--sensors", "2"]);
        assert_eq!(two["best_positions_m"].as_array().unwrap().len(), 2);
        assert!(f(&two["best_fitness"]) > f(&one["best_fitness"]));
        assert!(two["dense_sweep"].is_null());
    }

    #[test]
    fn bad_requests_name_what_is_wrong() {
        for (args, expect) in [
            (vec!["--fitness", "state:9"], "state 9"),
            (vec!["--fitness", "robust-quality"], "payloads"),
            (vec!["--fitness", "best"], "fitness"),
            (vec!["--fixed", "nope"], "no sensor 'nope'"),
            (vec!["--gramian", "discrete:0"], "sample_rate_hz"),
            (vec!["--sensors", "0"], "sensors"),
            (vec!["--population", "1"], "ga.population"),
            (
                vec![
                    "--fitness",
                    "robust-quality",
                    "--payloads",
                    "0.1..0.4:99999999999",
                ],
                "allowed 1..=64",
            ),
            (
                vec![
                    "--fitness",
                    "robust-quality",
                    "--payloads",
                    "gauss:0.1:99999999999",
                ],
                "allowed 1..=64",
            ),
        ] {
            let mut all = vec!["placement", TABLE3];
            all.extend(&args);
            let o = flexstate(&all);
            assert!(!o.status.success(), "{args:?} was accepted");
            let e = stderr(&o);
            assert!(e.contains(expect), "{args:?}: {e}");
            assert!(!e.contains("panicked"), "{args:?}: {e}");
        }
    }

    #[test]
    fn a_torque_driven_hub_needs_a_finite_horizon_gramian() {
        let text =
            std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/examples/rotary.toml"))
                .unwrap()
                .replace("input = \"motor_angle\"", "input = \"torque\"")
                .replace("joint_stiffness_n_m_rad = 150.0", "");
        let file = Scratch::new("torque.toml", &text);
        let o = flexstate(&["placement", file.path()]);
        assert!(!o.status.success());
        assert!(
            stderr(&o).contains("rigid-body") && stderr(&o).contains("finite-horizon"),
            "{}",
            stderr(&o)
        );
        let v = json(&[
            "placement",
            file.path(),
            "--json",
            "--gramian",
            "finite:1000:2000",
            "--dense-points",
            "201",
        ]);
        let best = f(&v["best_position_m"]);
        assert!((0.0..=0.8).contains(&best));
        assert!(v["gramian"].as_str().unwrap().contains("finite-horizon"));
    }
}

mod simulate {
    use super::*;
    use serde_json::Value;

    fn run(file: &str) -> Value {
        let o = flexstate(&["simulate", file, "--json"]);
        assert!(o.status.success(), "{}", stderr(&o));
        serde_json::from_str(&stdout(&o)).expect("valid JSON")
    }

    /// `flexstate simulate` on the scenario `text` (written beside the shipped scenarios,
    /// whose robot paths are relative to them) fails, its error naming `expect`, with no
    /// panic.
    fn assert_refused(text: &str, expect: &str) {
        static NEXT: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
        let k = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("examples/scenarios");
        let path = dir.join(format!(".refused-{}-{k}.toml", std::process::id()));
        std::fs::write(&path, text).unwrap();
        let o = flexstate(&["simulate", path.to_str().unwrap()]);
        let _ = std::fs::remove_file(&path);
        assert!(!o.status.success(), "{expect}: accepted");
        assert!(stderr(&o).contains(expect), "{expect}: {}", stderr(&o));
        assert!(!stderr(&o).contains("panicked"), "{}", stderr(&o));
    }

    fn rms_error(v: &Value, name: &str) -> f64 {
        v["estimators"]
            .as_array()
            .unwrap()
            .iter()
            .find(|e| e["name"] == name)
            .unwrap_or_else(|| panic!("no estimator {name}"))["tip_rms_error_m"]
            .as_f64()
            .unwrap()
    }

    #[test]
    fn wrong_payload_models_track_the_tip_far_worse_and_sliding_mode_does_not_help() {
        // §5.5.2 / Figure 63: every single-model observer degrades with payload error, and the
        // sliding-mode observers are no better than the Kalman filter.
        let good = run("examples/scenarios/observers-correct-model.toml");
        let heavy = run("examples/scenarios/observers-heavy-model.toml");
        let light = run("examples/scenarios/observers-light-model.toml");
        let names = [
            "luenberger",
            "kalman",
            "sliding-mode",
            "sliding-mode (boundary)",
        ];
        for name in names {
            let g = rms_error(&good, name);
            assert!(g < 1e-4, "{name}: correct model error {g} m");
            for wrong in [&heavy, &light] {
                assert!(rms_error(wrong, name) > 100.0 * g, "{name}");
            }
        }
        for wrong in [&heavy, &light] {
            let kalman = rms_error(wrong, "kalman");
            for name in ["sliding-mode", "sliding-mode (boundary)"] {
                assert!(rms_error(wrong, name) > 0.99 * kalman, "{name} vs kalman");
            }
        }
    }

    #[test]
    fn lqr_settles_much_faster_than_the_pid_baseline() {
        let lqr = run("examples/scenarios/closed-loop-lqr.toml");
        let pid = run("examples/scenarios/closed-loop-pid.toml");
        assert_eq!(lqr["stable"], Value::Bool(true));
        assert_eq!(pid["stable"], Value::Bool(true));
        let (tl, tp) = (
            lqr["cycle_time_s"].as_f64().unwrap(),
            pid["cycle_time_s"].as_f64().unwrap(),
        );
        assert!(tl < 0.2 * tp, "cycle {tl} s vs {tp} s");
        let resid = |v: &Value| {
            v["moves"][0]["residual_vibration_rms_m_s2"]
                .as_f64()
                .unwrap()
        };
        assert!(resid(&lqr) < 0.4 * resid(&pid));
        assert!(lqr["settle_time_s"].as_f64().unwrap() < 1.0);
        assert!(lqr["design_closed_loop_radius"].as_f64().unwrap() < 1.0);
    }

    #[test]
    fn payload_ekf_finds_the_payload_and_follows_a_pick() {
        // Starts at 0.2 kg, true 0.281 kg, 0.424 kg after the pick at 6 s.
        let v = run("examples/scenarios/payload-ekf.toml");
        let ekf = &v["estimators"][0];
        let m = ekf["final_payload_kg"].as_f64().unwrap();
        assert!((m - 0.424).abs() < 0.01, "{m}");
        // The fixed nominal Kalman filter loses the tip after the pick; the EKF does not.
        let fixed = v["estimators"][1]["tip_rms_error_m"].as_f64().unwrap();
        assert!(ekf["tip_rms_error_m"].as_f64().unwrap() < 0.1 * fixed);
        assert!(v["estimators"][1]["final_payload_kg"].is_null());
    }

    #[test]
    fn scheduled_lqr_stays_stable_where_a_heavy_static_design_does_not() {
        // §6.8.1 on the light-gripper cycle (0.2 kg + a 0.3 kg part, tip accelerometer only).
        let heavy = run("examples/scenarios/light-gripper-static-lqr-heavy.toml");
        assert_eq!(heavy["stable"], false);
        assert!(heavy["residual_vibration_rms_m_s2"][8].is_null());
        let nominal = run("examples/scenarios/light-gripper-static-lqr.toml");
        let scheduled = run("examples/scenarios/light-gripper-scheduled-lqr.toml");
        assert_eq!(nominal["stable"], true);
        assert_eq!(scheduled["stable"], true);
        // The bank follows the pick and the drop; with the part on (moves 4–6) the scheduled
        // loop leaves less residual vibration than the design for the bare gripper.
        let sel: Vec<f64> = scheduled["selected_at_end_of_moves_kg"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        // The part is on from the dwell of move 2 (truth 0.5 kg): the bank reads 0.25 kg at
        // its end and 0.5 from move 3 on (with the low-gain inflation of 1e4 it read 0.2 kg
        // until move 4).
        assert_eq!(sel, [0.2, 0.25, 0.5, 0.5, 0.5, 0.5, 0.2, 0.2, 0.2]);
        let loaded = |v: &Value| -> f64 {
            (3..6)
                .map(|m| v["residual_vibration_rms_m_s2"][m].as_f64().unwrap())
                .sum()
        };
        assert!(
            loaded(&scheduled) < 0.5 * loaded(&nominal),
            "{} vs {}",
            loaded(&scheduled),
            loaded(&nominal)
        );
    }

    #[test]
    fn a_moving_bank_walks_out_to_a_payload_outside_its_grid() {
        // Truth 0.381 kg, grid 0.200–0.300 kg: the moving bank re-centres twice and ends on
        // 0.375 kg (the nearest value of its final grid 0.300–0.400 kg).
        let v = run("examples/scenarios/bank-moving.toml");
        let (fixed, moving) = (&v["estimators"][0], &v["estimators"][1]);
        assert_eq!(fixed["regrids"], 0);
        assert!(moving["regrids"].as_u64().unwrap() >= 1);
        let m = moving["final_payload_kg"].as_f64().unwrap();
        assert!((m - 0.375).abs() < 1e-9, "{m}");
        assert!(fixed["final_payload_kg"].as_f64().unwrap() <= 0.3 + 1e-12);
        assert!(
            moving["tip_rms_error_m"].as_f64().unwrap()
                < 0.5 * fixed["tip_rms_error_m"].as_f64().unwrap()
        );
    }

    #[test]
    fn a_bank_with_fault_detection_excludes_a_dead_accelerometer() {
        let v = run("examples/scenarios/bank-sensor-fault.toml");
        let (with, without) = (&v["estimators"][0], &v["estimators"][1]);
        assert_eq!(with["excluded_sensor"], "tip");
        assert_eq!(with["final_payload_kg"].as_f64(), Some(0.275));
        assert!(without["excluded_sensor"].is_null());
        assert!(
            with["tip_rms_error_m"].as_f64().unwrap()
                < 0.3 * without["tip_rms_error_m"].as_f64().unwrap()
        );
        // An absurd candidate count is refused before anything is allocated.
        let huge = std::fs::read_to_string(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/examples/scenarios/bank-payload.toml"
        ))
        .unwrap()
        .replace("\"0.2..0.3:5\"", "\"0.2..0.3:99999999999\"");
        let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("examples/scenarios");
        let path = dir.join(format!(".huge-{}.toml", std::process::id()));
        std::fs::write(&path, huge).unwrap();
        let o = flexstate(&["simulate", path.to_str().unwrap()]);
        let _ = std::fs::remove_file(&path);
        assert!(!o.status.success());
        assert!(
            stderr(&o).contains("a bank takes at most"),
            "{}",
            stderr(&o)
        );
        assert!(!stderr(&o).contains("panicked") && !stderr(&o).contains("memory allocation"));
        // A fault on a sensor the run does not have, or without a value, is refused.
        let base = std::fs::read_to_string(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/examples/scenarios/bank-sensor-fault.toml"
        ))
        .unwrap();
        for (from, to, expect) in [
            (
                "sensor = \"tip\"",
                "sensor = \"nose\"",
                "sensor_faults[0].sensor",
            ),
            (
                "kind = \"dead\"",
                "kind = \"stuck\"",
                "sensor_faults[0].value",
            ),
            (
                "kind = \"dead\"",
                "kind = \"melted\"",
                "sensor_faults[0].kind",
            ),
        ] {
            assert_refused(&base.replace(from, to), expect);
        }
    }

    #[test]
    fn payload_bank_selects_0_275_kg_for_0_281_kg_and_follows_the_pick_and_place() {
        // §6.4.1 (Table 11 candidates) and §6.6 (Table 13 with the 0.143 kg payload).
        let v = run("examples/scenarios/bank-payload.toml");
        assert_eq!(v["estimators"][0]["final_payload_kg"].as_f64(), Some(0.275));
        let m = v["estimators"][1]["final_payload_kg"].as_f64().unwrap();
        assert!(
            (m - 0.281).abs() < (0.25f64 - 0.281).abs(),
            "weighted average {m}"
        );
        // The state-difference sub-estimator: switching selects 0.275 kg, weighted averaging
        // lands between the two best candidates (0.275, 0.300), nearer the truth.
        assert_eq!(v["estimators"][2]["final_payload_kg"].as_f64(), Some(0.275));
        let m = v["estimators"][3]["final_payload_kg"].as_f64().unwrap();
        assert!(m > 0.275 && m < 0.3 && (m - 0.281).abs() < 0.006, "{m}");
        assert!(!v["payload_estimate_kg"].as_array().unwrap().is_empty());
        let pp = run("examples/scenarios/pick-and-place-bank.toml");
        let at_end: Vec<f64> = pp["selected_at_end_of_moves_kg"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        // The state-difference bank (first, so in the timeline): the gripper mass, 0.50 kg
        // from the pick at station 2 to the drop at station 6, the gripper mass again.
        assert_eq!(at_end, [0.35, 0.5, 0.5, 0.5, 0.5, 0.5, 0.35, 0.35, 0.35]);
        // The output-residual bank agrees at the end (it read 0.40 kg with the low-gain
        // filter's old noise inflation of 1e4).
        assert_eq!(pp["estimators"][1]["final_payload_kg"].as_f64(), Some(0.35));
        // With the 0.059 kg part (truth 0.419 kg) the output-residual bank (first there)
        // reads the nearest candidate, 0.40 kg, at the end of every move with the part
        // held (it read 0.45 at moves 2 and 4 with the old inflation).
        let light = run("examples/scenarios/pick-and-place-light-part.toml");
        let at_end: Vec<f64> = light["selected_at_end_of_moves_kg"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        assert_eq!(at_end, [0.35, 0.4, 0.4, 0.4, 0.4, 0.4, 0.35, 0.35, 0.35]);
    }

    #[test]
    fn cart_damping_bank_finds_the_true_2000_n_s_per_m() {
        let v = run("examples/scenarios/bank-cart-damping.toml");
        assert_eq!(
            v["estimators"][0]["final_parameters"]["cart_damping_n_s_m"].as_f64(),
            Some(2000.0)
        );
        assert!(v["estimators"][0]["final_payload_kg"].is_null());
    }

    #[test]
    fn gain_scheduled_lqr_closes_the_pick_and_place_cycle_far_faster_than_pid() {
        let lqr = run("examples/scenarios/pick-and-place-scheduled-lqr.toml");
        let pid = run("examples/scenarios/pick-and-place-bank.toml");
        assert_eq!(lqr["stable"], Value::Bool(true));
        assert!(lqr["design_closed_loop_radius"].as_f64().unwrap() < 1.0);
        assert!(lqr["scheduling_variation"].as_f64().unwrap() > 0.0);
        assert!(
            lqr["cycle_time_s"].as_f64().is_some(),
            "every move settles under the scheduled LQR"
        );
        let worst = |v: &Value| {
            v["residual_vibration_rms_m_s2"]
                .as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap())
                .fold(0.0, f64::max)
        };
        assert!(
            worst(&lqr) < 0.1 * worst(&pid),
            "{} vs {}",
            worst(&lqr),
            worst(&pid)
        );
    }

    #[test]
    fn csv_has_a_row_per_sample_and_a_column_per_estimator() {
        let csv = PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
            .join(format!("{}-run.csv", std::process::id()));
        let o = flexstate(&[
            "simulate",
            "examples/scenarios/observers-correct-model.toml",
            "--csv",
            csv.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        let text = std::fs::read_to_string(&csv).unwrap();
        let _ = std::fs::remove_file(&csv);
        let mut lines = text.lines();
        let header = lines.next().unwrap();
        assert!(
            header.starts_with(
                "t_s,reference,command,tip_true_m,tip_acceleration_m_s2,payload_kg,tip_est_luenberger,tip_est_kalman"
            ),
            "{header}"
        );
        assert_eq!(header.split(',').count(), 10);
        assert_eq!(lines.count(), 8335);
    }

    #[test]
    fn bad_scenarios_name_the_field() {
        let base = std::fs::read_to_string(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/examples/scenarios/observers-correct-model.toml"
        ))
        .unwrap();
        for (from, to, expect) in [
            (
                "sensors = [\"tip\"]",
                "sensors = [\"nose\"]",
                "no sensor 'nose'",
            ),
            ("max_velocity = 2.0", "max_velocity = -2.0", "motion"),
            (
                "observer = \"kalman\"",
                "observer = \"magic\"",
                "estimators[1].observer",
            ),
            ("tip_mass_kg = 0.281", "tip_mass_kg = -1.0", "tip.mass_kg"),
            (
                "robot = \"../flashman-table3.toml\"",
                "robot = \"missing.toml\"",
                "cannot read",
            ),
        ] {
            assert!(base.contains(from), "{from}");
            assert_refused(&base.replace(from, to), expect);
        }
    }

    #[test]
    fn an_imported_modal_robot_simulates_like_the_link_it_was_exported_from() {
        // §6.4.1 on FLASHMan's modal export, the truth interpolated at 0.281 kg between its
        // 0.275 and 0.3 kg sets: the bank selects 0.275 kg as on the link robot, and its tip
        // error is the link run's within 5 % (measured: 2.334 against 2.326 mm; the link's
        // truth has its own basis, the export's is the bank's model family).
        let modal = run("examples/scenarios/modal-bank-payload.toml");
        let link = run("examples/scenarios/bank-payload.toml");
        assert_eq!(
            modal["estimators"][0]["final_payload_kg"].as_f64(),
            Some(0.275)
        );
        let (a, b) = (rms_error(&modal, "mmsae"), rms_error(&link, "mmsae"));
        assert!((a - b).abs() < 0.05 * b, "{a} against {b}");
        assert!(
            rms_error(&modal, "kalman-0.25") > 2.0 * a,
            "a wrong model is worse"
        );
        assert_eq!(modal["truth_payload_kg"].as_f64(), Some(0.281));
        assert_eq!(
            modal["estimators"][1]["model_payload_kg"].as_f64(),
            Some(0.25)
        );
    }

    #[test]
    fn a_chain_simulates_with_its_elbow_moving_and_the_pose_scheduled_bank_follows() {
        // The two-link arm through its workspace with a pick at 3 s, on its cart and on a
        // hub: the pose-scheduled bank holds 0.15 kg before the pick and 0.35 kg after, its
        // tip within 1 mm RMS (measured 0.68 mm on the cart, 0.67 mm on the hub); the bank
        // fixed at 45° reads the tip along the 45° forearm (57 and 43 mm).
        // The three-link arm scheduled over elbow and wrist: the same, 0.53 mm against
        // 69 mm for the bank fixed at the file's pose.
        for scenario in [
            "chain-pose-bank.toml",
            "chain-hub-pose-bank.toml",
            "chain-three-link-pose-bank.toml",
        ] {
            let v = run(&format!("examples/scenarios/{scenario}"));
            let est = &v["estimators"][0];
            assert_eq!(est["name"], "pose-scheduled");
            assert_eq!(
                est["final_payload_kg"].as_f64().map(|m| (m * 1e3).round()),
                Some(350.0)
            );
            let before = v["payload_estimate_kg"]
                .as_array()
                .unwrap()
                .iter()
                .rfind(|p| p[0].as_f64().unwrap() < 3.0)
                .unwrap()[1]
                .as_f64()
                .unwrap();
            assert!((before - 0.15).abs() < 1e-9, "before the pick: {before} kg");
            let scheduled = rms_error(&v, "pose-scheduled");
            assert!(scheduled < 1e-3, "{scenario}: {scheduled} m");
            let fixed = v["estimators"][1]["name"].as_str().unwrap().to_owned();
            assert!(rms_error(&v, &fixed) > 10.0 * scheduled, "{scenario}");
            assert_eq!(v["stable"], true);
        }
    }

    #[test]
    fn a_state_space_robot_simulates_with_its_own_matrices_as_the_truth() {
        // The two-mass gantry at 0.3 kg: the Kalman filter on the right set tracks the
        // payload's displacement within 0.01 mm RMS (measured 0.005), the one on the 0.2 kg
        // set more than 100 times worse (1.26 mm); with two of its three outputs too.
        let v = run("examples/scenarios/state-space-observers.toml");
        let (right, wrong) = (rms_error(&v, "kalman-0.3"), rms_error(&v, "kalman-0.2"));
        assert!(right < 1e-5, "{right} m");
        assert!(wrong > 100.0 * right, "{wrong} against {right}");
        assert!(rms_error(&v, "poles-0.3") < 1e-4);
        // The bank over the robot's sets, built as the service builds a run's: it settles on
        // the truth's set and tracks the tip as well as the filter on the right set.
        let bank = v["estimators"]
            .as_array()
            .unwrap()
            .iter()
            .find(|e| e["name"] == "bank")
            .unwrap();
        assert_eq!(bank["final_payload_kg"].as_f64(), Some(0.3), "{bank}");
        assert!(rms_error(&v, "bank") < 1e-4, "{bank}");
        assert_eq!(v["stable"], true);
        let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("examples/scenarios");
        let text = std::fs::read_to_string(dir.join("state-space-observers.toml")).unwrap();
        let two = Scratch::new(
            "ss-two.toml",
            &text
                .replace("[truth]", "sensors = [\"cart_acc\", \"tip_acc\"]\n[truth]")
                .replace(
                    "../state-space/two-mass.toml",
                    dir.join("../state-space/two-mass.toml").to_str().unwrap(),
                ),
        );
        let v = json(&["simulate", two.path(), "--json"]);
        assert!(rms_error(&v, "kalman-0.3") < 1e-4);
    }

    #[test]
    fn the_new_robot_kinds_refuse_what_they_cannot_simulate_naming_the_key() {
        let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("examples/scenarios");
        let modal = std::fs::read_to_string(dir.join("modal-bank-payload.toml")).unwrap();
        let chain = std::fs::read_to_string(dir.join("chain-pose-bank.toml")).unwrap();
        let ss = std::fs::read_to_string(dir.join("state-space-observers.toml")).unwrap();
        // The two-mass robot without its tip row (a scratch file, named by absolute path).
        let no_tip = Scratch::new(
            "no-tip.toml",
            &std::fs::read_to_string(dir.join("../state-space/two-mass.toml"))
                .unwrap()
                .replace("tip_position = [0.0, 1.0, 0.0, 0.0]", ""),
        );
        for (text, expect) in [
            // The modal scenario's truth value on the thesis mass-spring: outside its sets.
            (
                modal.replace(
                    "../modal/flashman-table10-modal.toml",
                    "../state-space/thesis-mass-spring.toml",
                ),
                "truth.value",
            ),
            // An imported robot's sets have their own coordinates: no pick.
            (
                modal.clone() + "\n[[events]]\nt_s = 1.0\ntip_mass_kg = 0.3\n",
                "events",
            ),
            (
                modal.replace("value = 0.281", "tip_mass_kg = 0.281"),
                "truth.tip_mass_kg",
            ),
            (modal.replace("value = 0.281", "value = 7.0"), "truth.value"),
            // A state-space robot: no drive for PID, no pose grid for a bank, no modal model
            // for the LQR or a shaper, no payload events, and its tip must be named.
            (
                ss.replace("[truth]", "[controller]\nkind = \"pid\"\nkp = 0.1\n[truth]"),
                "controller.kind",
            ),
            (
                ss.replace("[truth]", "[controller]\nkind = \"lqr\"\n[truth]"),
                "controller.kind",
            ),
            (
                ss.replace(
                    "candidates = \"0.2,0.3,0.4\"",
                    "candidates = \"0.2,0.3,0.4\"\nposes_deg = \"0,10\"",
                ),
                "poses_deg",
            ),
            (
                ss.replace(
                    "acceleration = 5.0",
                    "acceleration = 5.0\nshaper = { kind = \"zv\", mode = \"beam_1\" }",
                ),
                "motion.shaper",
            ),
            (
                ss.clone() + "\n[[events]]\nt_s = 1.0\ntip_mass_kg = 0.2\n",
                "events",
            ),
            (
                ss.replace("value = 0.3", "tip_mass_kg = 0.3"),
                "truth.tip_mass_kg",
            ),
            (
                ss.replace("[truth]", "sensors = [\"gyro\"]\n[truth]"),
                "gyro",
            ),
            (
                ss.replace("../state-space/two-mass.toml", no_tip.path()),
                "tip_position",
            ),
            (
                modal.replace("model_value = 0.25", "model_tip_mass_kg = 0.25"),
                "estimators[1].model_tip_mass_kg",
            ),
            (
                modal.replace("selection = \"switching\"", "poses_deg = \"0,10\""),
                "poses_deg",
            ),
            (
                modal.replace("[truth]", "[truth]\nelbow_deg = 10.0"),
                "truth.elbow_deg",
            ),
            (
                chain.replace("elbow_period_s = 8.0", ""),
                "truth.elbow_period_s",
            ),
            (
                chain.replace("tip_mass_kg = 0.15", "value = 0.15"),
                "truth.value",
            ),
            (
                chain.replace("[truth]", "[truth]\nmodes_per_link = 9"),
                "modes_per_link",
            ),
            // Every joint's motion, or the elbow keys, not both; one table per joint.
            (
                chain.replace("[motion]", "[[truth.joints]]\ndeg = 10.0\n\n[motion]"),
                "truth.joints",
            ),
            (
                chain
                    .replace(
                        "elbow_deg = 0.0\nelbow_to_deg = 150.0\nelbow_period_s = 8.0",
                        "",
                    )
                    .replace(
                        "[motion]",
                        "[[truth.joints]]\ndeg = 10.0\n\n[[truth.joints]]\n\n[motion]",
                    ),
                "truth.joints",
            ),
            (
                chain
                    .replace(
                        "elbow_deg = 0.0\nelbow_to_deg = 150.0\nelbow_period_s = 8.0",
                        "",
                    )
                    .replace("[motion]", "[[truth.joints]]\nto_deg = 10.0\n\n[motion]"),
                "truth.joints[0].period_s",
            ),
            (
                chain.replace(
                    "poses_deg = \"0..150:11\"",
                    "poses_deg = [\"0..150:11\", \"0\"]",
                ),
                "estimators[0].bank.poses_deg",
            ),
            // The payload EKF differentiates a link's model.
            (
                chain[..chain.find("[[estimators]]\nname = \"fixed-45\"").unwrap()].to_owned()
                    + "[[estimators]]\nname = \"ekf\"\nobserver = \"payload_ekf\"\n",
                "estimators[1].observer",
            ),
        ] {
            assert_refused(&text, expect);
        }
    }
}

mod design {
    use super::*;
    use serde_json::Value;

    fn matrix(v: &Value) -> Vec<Vec<f64>> {
        v.as_array()
            .unwrap()
            .iter()
            .map(|r| {
                r.as_array()
                    .unwrap()
                    .iter()
                    .map(|x| x.as_f64().unwrap())
                    .collect()
            })
            .collect()
    }

    #[test]
    fn design_json_lets_a_script_check_the_gains() {
        let o = flexstate(&["design", "examples/flashman-table3.toml", "--json"]);
        assert!(o.status.success(), "{}", stderr(&o));
        let v: Value = serde_json::from_str(&stdout(&o)).unwrap();
        let ad = matrix(&v["ad"]);
        assert_eq!(ad.len(), 6);
        assert_eq!(v["outputs"].as_array().unwrap().len(), 2);
        let l = matrix(&v["observer"]["l"]);
        assert_eq!((l.len(), l[0].len()), (6, 2));
        assert!(v["observer"]["riccati_residual"].as_f64().unwrap() < 1e-9);
        assert!(v["lqr"]["riccati_residual"].as_f64().unwrap() < 1e-9);
        assert_eq!(v["lqr"]["k"].as_array().unwrap().len(), 6);
        // Separation on the design model: 12 loop eigenvalues, all inside the unit circle.
        let eig = v["closed_loop_eigenvalues"].as_array().unwrap();
        assert_eq!(eig.len(), 12);
        for e in eig {
            let (re, im) = (e[0].as_f64().unwrap(), e[1].as_f64().unwrap());
            assert!(re * re + im * im < 1.0);
        }
    }

    #[test]
    fn stability_map_shows_heavy_static_designs_failing_on_light_plants() {
        // §6.8.1: a static LQR designed for a heavy payload goes unstable on a light one.
        let o = flexstate(&[
            "design",
            "examples/flashman-table3.toml",
            "--json",
            "--stability-map",
            "0.1..0.6:6",
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        let v: Value = serde_json::from_str(&stdout(&o)).unwrap();
        let m = matrix(&v["stability_map"]["spectral_radius"]);
        for (i, row) in m.iter().enumerate() {
            assert!(row[i] < 1.0, "design {i} on its own payload");
        }
        assert!(
            m[5][0] > 1.0,
            "0.6 kg design on a 0.1 kg plant: {}",
            m[5][0]
        );
        assert!(
            m[0][5] < 1.0,
            "0.1 kg design on a 0.6 kg plant: {}",
            m[0][5]
        );
    }

    #[test]
    fn pole_placement_hits_the_poles_with_two_sensors_and_refuses_impossible_ones() {
        let o = flexstate(&[
            "design",
            "examples/flashman-table3.toml",
            "--json",
            "--observer",
            "poles",
            "--poles",
            "0.8,0.82,0.84,0.86,0.88,0.9",
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        let v: Value = serde_json::from_str(&stdout(&o)).unwrap();
        let mut got: Vec<f64> = v["observer"]["eigenvalues"]
            .as_array()
            .unwrap()
            .iter()
            .map(|e| e[0].as_f64().unwrap())
            .collect();
        got.sort_by(f64::total_cmp);
        for (g, w) in got.iter().zip([0.8, 0.82, 0.84, 0.86, 0.88, 0.9]) {
            assert!((g - w).abs() < 1e-8, "{got:?}");
        }
        // Two sensors allow a pole at most twice; outside the unit circle is refused.
        let o = flexstate(&[
            "design",
            "examples/flashman-table3.toml",
            "--observer",
            "poles",
            "--poles",
            "0.9,0.9,0.9,0.8,0.8,0.8",
        ]);
        assert!(!o.status.success());
        assert!(stderr(&o).contains("at most 2"), "{}", stderr(&o));
        let o = flexstate(&[
            "design",
            "examples/flashman-table3.toml",
            "--observer",
            "poles",
            "--poles",
            "1.1,0.9,0.9,0.8,0.8,0.7",
        ]);
        assert!(!o.status.success());
        assert!(stderr(&o).contains("unit circle"), "{}", stderr(&o));
        let o = flexstate(&["design", "examples/flashman.toml", "--lqr", "1,2"]);
        assert!(!o.status.success());
        assert!(stderr(&o).contains("three weights"), "{}", stderr(&o));
    }
}

mod migrate {
    use super::*;

    #[test]
    fn migrate_applies_the_schema_and_says_its_version() {
        let db = common::temp_db("cli-migrate");
        let db = db.display().to_string();
        let o = flexstate(&["migrate", "--database", &db]);
        assert!(o.status.success(), "{}", stderr(&o));
        // The latest migration's number (the schema this build knows).
        let latest = std::fs::read_dir("migrations/sqlite")
            .unwrap()
            .filter_map(|e| e.ok()?.file_name().to_str()?.get(..4)?.parse::<u32>().ok())
            .max()
            .unwrap();
        let said = format!("is at schema {latest}");
        assert!(stdout(&o).contains(&said), "{}", stdout(&o));
        assert!(std::path::Path::new(&db).exists());
    }
}

mod state_space {
    use super::*;
    use serde_json::Value;

    const THESIS: &str = "examples/state-space/thesis-mass-spring.toml";

    fn complex(v: &Value) -> Vec<(f64, f64)> {
        v.as_array()
            .expect("eigenvalue list")
            .iter()
            .map(|e| (e[0].as_f64().unwrap(), e[1].as_f64().unwrap()))
            .collect()
    }

    fn assert_poles(got: &[(f64, f64)], printed: &[(f64, f64)], tol: f64) {
        assert_eq!(got.len(), printed.len(), "{got:?}");
        for p in printed {
            let near = got
                .iter()
                .map(|g| (g.0 - p.0).hypot(g.1 - p.1))
                .fold(f64::INFINITY, f64::min);
            assert!(near < tol, "{p:?} is {near} from {got:?}");
        }
    }

    #[test]
    fn the_thesis_example_gives_eq_225_and_the_poles_of_eq_229() {
        let v = json(&[
            "design",
            THESIS,
            "--json",
            "--time",
            "continuous",
            "--at",
            "1",
            "--observer",
            "poles",
            "--poles=-5±1i",
            "--controller-poles=-1+1i,-1-1i",
            "--stability-map",
            "sets",
            "--stability-controller",
            "true",
        ]);
        // Eq. 225, entry by entry (printed to two decimals, exact here).
        let want = [
            [0.0, 1.0, 0.0, 0.0],
            [-2.0, -2.0, 1.0, 2.0],
            [0.0, 0.0, 7.5, 8.5],
            [0.0, 0.0, -18.5, -17.5],
        ];
        for (i, row) in want.iter().enumerate() {
            for (j, w) in row.iter().enumerate() {
                let g = v["closed_loop"]["matrix"][i][j].as_f64().unwrap();
                assert!(
                    (g - w).abs() < 1e-9,
                    "A_full[{i}][{j}] = {g}, eq. 225 prints {w}"
                );
            }
        }
        // Eq. 226 on the model; eq. 229 for the design at m = 1 on the m = 0.8 plant,
        // printed to four decimals.
        assert_poles(
            &complex(&v["closed_loop"]["eigenvalues"]),
            &[(-1.0, 1.0), (-1.0, -1.0), (-5.0, 1.0), (-5.0, -1.0)],
            1e-7,
        );
        let map = &v["stability_map"];
        assert_eq!(map["designed_values"], serde_json::json!([0.8, 1.0]));
        assert_eq!(map["measure"], "spectral_abscissa");
        assert_poles(
            &complex(&map["eigenvalues"][1][0]),
            &[
                (-1.9259, 5.6309),
                (-1.9259, -5.6309),
                (-0.9366, 0.7687),
                (-0.9366, -0.7687),
            ],
            1e-4,
        );
        let abscissa = map["value"][1][0].as_f64().unwrap();
        assert!((abscissa + 0.9366).abs() < 1e-4, "{abscissa}");
    }

    #[test]
    fn model_and_a_sampled_design_report_every_set() {
        let v = json(&["model", THESIS, "--json", "--sample-rate-hz", "100"]);
        assert_eq!(v["kind"], "state_space");
        let sets = v["sets"].as_array().unwrap();
        assert_eq!(sets.len(), 2);
        // m = 0.8: ω = √(k/m) = √1.25 rad/s.
        let f = sets[0]["natural_frequencies_hz"][0].as_f64().unwrap();
        assert!(
            (f - 1.25f64.sqrt() / std::f64::consts::TAU).abs() < 1e-12,
            "{f}"
        );
        assert!(sets[0]["discrete"]["ad"].is_array());
        // Sampled: Kalman observer, discrete controller poles, map over an interpolated grid.
        let v = json(&[
            "design",
            THESIS,
            "--json",
            "--at",
            "0.9",
            "--sample-rate-hz",
            "100",
            "--controller-poles=0.99±0.01i",
            "--stability-map",
            "0.8..1:5",
        ]);
        assert_eq!(v["time"], "discrete");
        assert_eq!(v["observer"]["kind"], "kalman");
        assert!(v["observer"]["riccati_residual"].as_f64().unwrap() < 1e-9);
        assert_poles(
            &complex(&v["controller"]["eigenvalues"]),
            &[(0.99, 0.01), (0.99, -0.01)],
            1e-9,
        );
        let map = &v["stability_map"];
        assert_eq!(map["measure"], "spectral_radius");
        for i in 0..5 {
            let r = map["value"][i][i].as_f64().unwrap();
            assert!(r < 1.0, "design on its own plant: {r}");
        }
    }

    #[test]
    fn placement_ranks_the_listed_outputs_by_their_worst_quality_over_the_sets() {
        // The lumped two-mass gantry: its three candidate sensors scored at each payload
        // set, the worst Q the score. One sensor: the payload's accelerometer (2.46e-6)
        // far ahead of the cart's encoder and accelerometer; two, noise-weighted: both
        // accelerometers; with the encoder fixed, the payload's accelerometer joins it.
        let file = "examples/state-space/two-mass.toml";
        let one = json(&["placement", file, "--json"]);
        assert_eq!(one["kind"], "state_space");
        assert_eq!(one["values"], serde_json::json!([0.2, 0.3, 0.4]));
        assert_eq!(one["subsets"], 3);
        assert_eq!(one["ranked"][0]["sensors"], serde_json::json!(["tip_acc"]));
        for c in one["ranked"].as_array().unwrap() {
            let q: Vec<f64> = c["quality"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap())
                .collect();
            let worst = q.iter().copied().fold(f64::INFINITY, f64::min);
            assert_eq!(c["worst_quality"].as_f64(), Some(worst));
        }
        let two = json(&[
            "placement",
            file,
            "--sensors",
            "2",
            "--noise-weighted",
            "--json",
        ]);
        assert_eq!(
            two["ranked"][0]["sensors"],
            serde_json::json!(["cart_acc", "tip_acc"])
        );
        let fixed = json(&[
            "placement",
            file,
            "--sensors",
            "2",
            "--noise-weighted",
            "--fixed",
            "cart_pos",
            "--json",
        ]);
        assert_eq!(fixed["subsets"], 2);
        assert_eq!(
            fixed["ranked"][0]["sensors"],
            serde_json::json!(["tip_acc", "cart_pos"])
        );
        // At one value; and the undamped thesis model over a finite horizon.
        let at = json(&["placement", file, "--at", "0.25", "--json"]);
        assert_eq!(at["values"], serde_json::json!([0.25]));
        let finite = json(&["placement", THESIS, "--gramian", "finite:100:500", "--json"]);
        assert!(finite["ranked"][0]["worst_quality"].as_f64().unwrap() > 0.0);
        let table = stdout(&flexstate(&["placement", file]));
        assert!(
            table.contains("tip_acc") && table.contains("worst Q"),
            "{table}"
        );
    }

    #[test]
    fn bad_files_and_flags_are_refused_naming_the_key() {
        let text = std::fs::read_to_string(THESIS).unwrap();
        let ragged = Scratch::new(
            "ragged.toml",
            &text.replace("a = [[0.0, 1.0], [-1.0, 0.0]]", "a = [[0.0, 1.0], [-1.0]]"),
        );
        let o = flexstate(&["model", ragged.path()]);
        assert!(!o.status.success());
        assert!(stderr(&o).contains("sets[0].a[1]"), "{}", stderr(&o));
        // The undamped mass-spring has no continuous gramian: the error names the key and
        // the gramian that exists; positional options are refused by name.
        let o = flexstate(&["placement", THESIS]);
        assert!(!o.status.success());
        assert!(
            stderr(&o).contains("gramian") && stderr(&o).contains("finite"),
            "{}",
            stderr(&o)
        );
        for (flag, value) in [
            ("--poses", "0..90:3"),
            ("--kind", "strain"),
            ("--population", "5"),
        ] {
            let o = flexstate(&["placement", THESIS, flag, value]);
            assert!(!o.status.success());
            assert!(stderr(&o).contains(&flag[2..]), "{flag}: {}", stderr(&o));
        }
        let o = flexstate(&["placement", THESIS, "--sensors", "2"]);
        assert!(stderr(&o).contains("sensors"), "{}", stderr(&o));
        let o = flexstate(&["placement", THESIS, "--fixed", "gyro"]);
        assert!(stderr(&o).contains("fixed"), "{}", stderr(&o));
        // Several sets need --at; a continuous design needs placed observer poles.
        let o = flexstate(&["design", THESIS, "--controller-poles=-1±1i"]);
        assert!(stderr(&o).contains("--at"), "{}", stderr(&o));
        let o = flexstate(&[
            "design",
            THESIS,
            "--at",
            "1",
            "--time",
            "continuous",
            "--controller-poles=-1±1i",
        ]);
        assert!(stderr(&o).contains("--observer poles"), "{}", stderr(&o));
        let o = flexstate(&["design", THESIS, "--at", "1", "--controller-poles=-1±1"]);
        assert!(stderr(&o).contains("not a pole"), "{}", stderr(&o));
        let o = flexstate(&[
            "design",
            THESIS,
            "--at",
            "2",
            "--controller-poles=0.9±0.01i",
        ]);
        assert!(
            stderr(&o).contains("mass_kg") && stderr(&o).contains("[0.8, 1]"),
            "{}",
            stderr(&o)
        );
        // A link robot's design has no --time.
        let o = flexstate(&["design", "examples/flashman.toml", "--time", "continuous"]);
        assert!(!o.status.success());
        assert!(stderr(&o).contains("state_space robots"), "{}", stderr(&o));
    }
}

mod modal {
    use super::*;
    use serde_json::Value;

    #[test]
    fn flashman_exported_and_read_back_gives_the_same_model_and_design() {
        let link = "examples/flashman-table10.toml";
        let o = flexstate(&["model", link, "--export-modal", "0.2,0.281,0.4"]);
        assert!(o.status.success(), "{}", stderr(&o));
        let export = Scratch::new("flashman-modal.toml", &stdout(&o));
        let (a, b) = (
            json(&[
                "model",
                export.path(),
                "--json",
                "--at",
                "0.281",
                "--sample-rate-hz",
                "1000",
            ]),
            json(&["model", link, "--json", "--sample-rate-hz", "1000"]),
        );
        assert_eq!(a["kind"], "modal");
        assert_eq!(a["mode_labels"], b["mode_labels"]);
        for key in [
            "natural_frequencies_hz",
            "damped_frequencies_hz",
            "damping_ratios",
            "state_space",
            "discrete",
        ] {
            assert_close(&a[key], &b[key], 1e-9, key);
        }
        // The design (Kalman observer, LQR) and its payload stability map over the sets.
        let (a, b) = (
            json(&[
                "design",
                export.path(),
                "--json",
                "--at",
                "0.281",
                "--stability-map",
                "sets",
            ]),
            json(&["design", link, "--json", "--stability-map", "0.2..0.4:2"]),
        );
        for key in ["ad", "bd", "outputs"] {
            assert_close(&a[key], &b[key], 1e-9, key);
        }
        assert_close(&a["observer"]["l"], &b["observer"]["l"], 1e-9, "l");
        assert_close(&a["lqr"]["k"], &b["lqr"]["k"], 1e-9, "k");
        // Discrete eigenvalues (|λ| < 1): within 1e-9 of each other, [re, im] in order.
        for (x, y) in [
            (&a["closed_loop_eigenvalues"], &b["closed_loop_eigenvalues"]),
            (&a["observer"]["eigenvalues"], &b["observer"]["eigenvalues"]),
            (
                &a["lqr"]["closed_loop_eigenvalues"],
                &b["lqr"]["closed_loop_eigenvalues"],
            ),
        ] {
            let flat = |v: &Value| -> Vec<f64> {
                v.as_array()
                    .unwrap()
                    .iter()
                    .flat_map(|e| [e[0].as_f64().unwrap(), e[1].as_f64().unwrap()])
                    .collect()
            };
            let (x, y) = (flat(x), flat(y));
            assert_eq!(x.len(), y.len());
            let gap = x
                .iter()
                .zip(&y)
                .map(|(p, q)| (p - q).abs())
                .fold(0.0, f64::max);
            assert!(gap < 1e-9, "eigenvalues differ by {gap}");
        }
        // Residuals are rounding (1e-16): both small, not equal.
        for d in [&a, &b] {
            assert!(d["observer"]["riccati_residual"].as_f64().unwrap() < 1e-12);
            assert!(d["lqr"]["riccati_residual"].as_f64().unwrap() < 1e-9);
        }
        let map = &a["stability_map"];
        assert_eq!(map["parameter"], "tip_mass_kg");
        assert_eq!(
            map["designed_payloads_kg"],
            serde_json::json!([0.2, 0.281, 0.4])
        );
        // The corners are the link's 0.2 and 0.4 kg designs on each other's plants.
        let (ma, mb) = (
            &map["spectral_radius"],
            &b["stability_map"]["spectral_radius"],
        );
        for (i, j) in [(0, 0), (0, 2), (2, 0), (2, 2)] {
            let (x, y) = (
                ma[i][j].as_f64().unwrap(),
                mb[i / 2][j / 2].as_f64().unwrap(),
            );
            assert!((x - y).abs() < 1e-9, "[{i}][{j}] {x} vs {y}");
        }
    }

    #[test]
    fn a_modal_file_needs_its_set_and_its_sensors_on_stations() {
        let link = "examples/flashman-table10.toml";
        let o = flexstate(&["model", link, "--export-modal", "0.2,0.3"]);
        let text = stdout(&o);
        let export = Scratch::new("two-sets.toml", &text);
        let o = flexstate(&["model", export.path()]);
        assert!(!o.status.success());
        assert!(stderr(&o).contains("--at"), "{}", stderr(&o));
        let o = flexstate(&["model", export.path(), "--at", "0.5"]);
        assert!(
            stderr(&o).contains("tip_mass_kg") && stderr(&o).contains("[0.2, 0.3]"),
            "{}",
            stderr(&o)
        );
        // A sensor off the stations.
        let off = Scratch::new(
            "off.toml",
            &text.replacen("location_m = 0.239", "location_m = 0.25", 1),
        );
        let o = flexstate(&["model", off.path(), "--at", "0.2"]);
        assert!(stderr(&o).contains("not a station"), "{}", stderr(&o));
        // Placement needs the nominal set and places at stations (0.42/9 m apart here).
        let o = flexstate(&["placement", export.path(), "--fitness", "quality"]);
        assert!(!o.status.success());
        assert!(stderr(&o).contains("--at"), "{}", stderr(&o));
        let v = json(&["placement", export.path(), "--at", "0.3", "--json"]);
        let y = v["best_position_m"].as_f64().unwrap();
        let k = (y / (0.42 / 9.0)).round();
        assert!(
            (y - k * 0.42 / 9.0).abs() < 1e-12 || [0.0, 0.239, 0.42].contains(&y),
            "{y}"
        );
        let o = flexstate(&["model", export.path(), "--export-modal", "0.2"]);
        assert!(stderr(&o).contains("export_modal"), "{}", stderr(&o));
    }
}

mod chain {
    use super::*;

    const TWO_LINK: &str = "examples/chain/two-link.toml";
    const HUB: &str = "examples/chain/two-link-hub.toml";
    const THREE: &str = "examples/chain/three-link.toml";

    /// `model --json`'s natural frequencies, Hz.
    fn frequencies_hz(m: &serde_json::Value) -> Vec<f64> {
        m["natural_frequencies_hz"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect()
    }

    /// `placement` robust over `poses` with two accelerometers: the worst pose's Q at the
    /// robust placement and at the optimum of the file's pose, and the report.
    fn robust_over_poses(robot: &str, poses: &str) -> (f64, f64, serde_json::Value) {
        let v = json(&[
            "placement",
            robot,
            "--json",
            "--sensors",
            "2",
            "--fitness",
            "robust-quality",
            "--robust-over",
            "pose",
            "--poses",
            poses,
        ]);
        let r = &v["robust"];
        let (best, single) = (
            r["minimum_quality_at_best"].as_f64().unwrap(),
            r["minimum_quality_at_nominal_optimum"].as_f64().unwrap(),
        );
        (best, single, v)
    }

    /// `design --stability-map` over 0.1–0.3 kg: an LQR gain per state (`states`), and the
    /// design on its own plant stable.
    fn assert_design_is_stable_on_its_plant(robot: &str, states: usize) {
        let d = json(&["design", robot, "--json", "--stability-map", "0.1..0.3:3"]);
        assert_eq!(d["lqr"]["k"].as_array().unwrap().len(), states);
        let r = d["stability_map"]["spectral_radius"][1][1]
            .as_f64()
            .unwrap();
        assert!(r < 1.0, "{robot}: a design on its own plant: {r}");
    }

    #[test]
    fn the_two_link_example_goes_through_model_placement_and_design() {
        let m = json(&["model", TWO_LINK, "--json"]);
        assert_eq!(m["kind"], "chain");
        assert_eq!(
            m["mode_labels"],
            serde_json::json!(["beam_1", "beam_2", "drive", "beam_3"])
        );
        // The core's FE check at 45° (tests in model::chain_amm): 4.7487, 19.148, 23.827 Hz.
        let f = frequencies_hz(&m);
        for (g, w) in f.iter().zip([4.7487, 19.148, 23.827]) {
            assert!((g / w - 1.0).abs() < 1e-3, "{f:?}");
        }
        // Accelerometer rows satisfy C = C_pos·A² (eq. 143) here as on one link.
        let outputs = m["state_space"]["outputs"].as_array().unwrap();
        assert_eq!(outputs.len(), 3);
        let p = json(&["placement", TWO_LINK, "--sensors", "2", "--json"]);
        let best = p["best_positions_m"].as_array().unwrap();
        assert!(
            best.iter()
                .all(|y| (0.0..=0.45).contains(&y.as_f64().unwrap()))
        );
        assert_design_is_stable_on_its_plant(TWO_LINK, 8);
    }

    #[test]
    fn robust_placement_over_the_workspace_beats_the_single_pose_optimum() {
        // Two accelerometers, robust over seven elbow angles 0–150°: the worst pose's Q at
        // the robust placement is at least the worst over the same poses of the optimum at
        // the file's pose (45°). Measured: 6.8e-7 against 2.3e-7.
        let (best, single, v) = robust_over_poses(TWO_LINK, "0..150:7");
        let r = &v["robust"];
        assert_eq!(r["poses_deg"].as_array().unwrap().len(), 7);
        assert!(best >= single, "robust {best} < single-pose {single}");
        let q: Vec<f64> = r["quality_at_best"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        assert_eq!(best, q.iter().copied().fold(f64::INFINITY, f64::min));
        for (args, key) in [
            (
                vec![
                    "placement",
                    TWO_LINK,
                    "--fitness",
                    "robust-quality",
                    "--robust-over",
                    "pose",
                ],
                "poses",
            ),
            (
                vec!["placement", TWO_LINK, "--poses", "0..90:3"],
                "robust_over",
            ),
            (
                vec![
                    "placement",
                    "examples/flashman.toml",
                    "--fitness",
                    "robust-quality",
                    "--robust-over",
                    "pose",
                    "--poses",
                    "0,90",
                ],
                "chain",
            ),
            (
                vec![
                    "placement",
                    TWO_LINK,
                    "--fitness",
                    "robust-quality",
                    "--robust-over",
                    "pose",
                    "--poses",
                    "0;10",
                ],
                "pose (joints)",
            ),
        ] {
            let o = flexstate(&args);
            assert!(!o.status.success(), "{args:?} was accepted");
            assert!(stderr(&o).contains(key), "{args:?}: {}", stderr(&o));
        }
    }

    #[test]
    fn the_modes_against_the_elbow_angle_cross_where_the_forearm_swings() {
        // model --over-pose: the first mode from 4.451 Hz straight to 7.924 Hz at 150° (the
        // FE check's figures), and the drive mode and the second beam mode trading places
        // between 0° and 50°.
        let v = json(&["model", TWO_LINK, "--json", "--over-pose", "0..150:7"]);
        let poses = v["poses"].as_array().unwrap();
        assert_eq!(poses.len(), 7);
        let f = |i: usize, k: usize| poses[i]["natural_frequencies_hz"][k].as_f64().unwrap();
        assert!((f(0, 0) - 4.4514).abs() < 1e-3 && (f(6, 0) - 7.9239).abs() < 1e-3);
        assert_eq!(poses[0]["mode_labels"][1], "drive");
        assert_eq!(poses[2]["mode_labels"][2], "drive");
        let o = flexstate(&["model", "examples/flashman.toml", "--over-pose", "0..90:2"]);
        assert!(stderr(&o).contains("over_pose"), "{}", stderr(&o));
    }

    #[test]
    fn the_arm_on_a_hub_goes_through_model_placement_and_design() {
        // examples/chain/two-link-hub.toml: the hub's angle is the rigid coordinate and the
        // motor angle the input; its modes are the core's FE-checked ones at 45° (4.307,
        // 16.53, 29.08 Hz: the drive mode, the hub on its joint, above the second beam mode).
        let m = json(&["model", HUB, "--json"]);
        assert_eq!(
            (m["kind"].as_str(), m["input"].as_str()),
            (Some("chain"), Some("motor angle"))
        );
        assert_eq!(
            m["mode_labels"],
            serde_json::json!(["beam_1", "beam_2", "drive", "beam_3"])
        );
        let f = frequencies_hz(&m);
        for (g, w) in f.iter().zip([4.3068, 16.527, 29.080]) {
            assert!((g / w - 1.0).abs() < 1e-3, "{f:?}");
        }
        // Robust over the workspace as on the cart (measured 6.8e-7 against 3.0e-7).
        let (best, single, _) = robust_over_poses(HUB, "0..150:7");
        assert!(best >= single, "robust {best} < single-pose {single}");
        assert_design_is_stable_on_its_plant(HUB, 8);
        // A hub and a cart together, or neither, or a torque hub with a joint spring: refused
        // by key.
        let text = std::fs::read_to_string(HUB).unwrap();
        let cart = "[cart]\nmass_kg = 10.0\ndamping_n_s_m = 1.0\n\n[belt]\nstiffness_n_m = 1e5\n\n";
        let hub = text.find("\n[hub]").unwrap() + 1;
        let after_hub = text.find("[[links]]").unwrap();
        for (i, (bad, key)) in [
            (format!("{}{cart}{}", &text[..hub], &text[hub..]), "cart"),
            (format!("{}{}", &text[..hub], &text[after_hub..]), "cart"),
            (
                text.replace("input = \"motor_angle\"", "input = \"torque\""),
                "hub.joint_stiffness_n_m_rad",
            ),
            (
                text.replace("inertia_kg_m2 = 0.01", "inertia_kg_m2 = -0.01"),
                "hub.inertia_kg_m2",
            ),
        ]
        .iter()
        .enumerate()
        {
            let f = Scratch::new(&format!("hub-bad-{i}.toml"), bad);
            let o = flexstate(&["model", f.path()]);
            assert!(!o.status.success(), "case {i} was accepted");
            assert!(stderr(&o).contains(key), "case {i}: {}", stderr(&o));
        }
    }

    #[test]
    fn the_three_link_arm_goes_through_model_and_placement_over_two_joints() {
        // examples/chain/three-link.toml: elbow and wrist; its modes are the core's
        // FE-checked ones (first 2.737 Hz at 45°, −30°); `--over-pose` and
        // `--robust-over pose` take both joints (`;` between a pose's angles). Robust over
        // five poses at the corners and middle of elbow 0–150° × wrist ±60°, two
        // accelerometers: worst Q 6.4e-7 against 2.9e-8 at the file pose's optimum.
        let m = json(&["model", THREE, "--json"]);
        let f0 = m["natural_frequencies_hz"][0].as_f64().unwrap();
        assert!((f0 - 2.7368).abs() < 1e-3, "{f0}");
        let v = json(&["model", THREE, "--json", "--over-pose", "0;-30,90;30"]);
        assert_eq!(v["poses"].as_array().unwrap().len(), 2);
        let (best, single, _) = robust_over_poses(THREE, "0;-60,0;60,75;0,150;-60,150;60");
        assert!(
            best >= 10.0 * single,
            "robust {best} against single-pose {single}"
        );
        let d = json(&["design", THREE, "--json"]);
        assert_eq!(d["lqr"]["k"].as_array().unwrap().len(), 10);
    }

    #[test]
    fn bad_chain_files_name_their_key() {
        let text = std::fs::read_to_string(TWO_LINK).unwrap();
        let cases = [
            (text.replace("[links.joint]", "[links.hinge]"), "links[1]"),
            (
                text.replace("angle_deg = 45.0", "angle_deg = 45.0\nangle_rad = 0.7"),
                "angle_deg or angle_rad",
            ),
            (
                text.replace("angle_deg = 45.0", "angle_deg = 400.0"),
                "links[1].joint.angle_rad",
            ),
            (
                text.replace("stiffness_n_m_rad = 40.0", "stiffness_n_m_rad = -4.0"),
                "links[1].joint.stiffness_n_m_rad",
            ),
            (
                text.replace("location_m = 0.45", "location_m = 0.5"),
                "sensors[2].location_m",
            ),
            (text.replace("modes = 3 ", "modes = 9 "), "basis.modes"),
        ];
        for (i, (bad, key)) in cases.iter().enumerate() {
            let f = Scratch::new(&format!("chain-bad-{i}.toml"), bad);
            let o = flexstate(&["model", f.path()]);
            assert!(!o.status.success(), "case {i} was accepted");
            assert!(stderr(&o).contains(key), "case {i}: {}", stderr(&o));
        }
        // A link's scenario runs on the chain too (its PID loop on the cart, a Kalman filter
        // on the chain's model at its pose), stable; a link-only key is refused by name.
        let robot = std::fs::canonicalize(TWO_LINK).unwrap();
        let pid = std::fs::read_to_string("examples/scenarios/closed-loop-pid.toml")
            .unwrap()
            .replace("../flashman-table3.toml", robot.to_str().unwrap());
        let scenario = Scratch::new("chain-scenario.toml", &pid);
        let v = json(&["simulate", scenario.path(), "--json"]);
        assert_eq!(v["stable"], true, "{v}");
        let ekf = Scratch::new(
            "chain-ekf.toml",
            &(pid + "\n[[estimators]]\nname = \"ekf\"\nobserver = \"payload_ekf\"\n"),
        );
        let o = flexstate(&["simulate", ekf.path()]);
        assert!(!o.status.success());
        assert!(stderr(&o).contains("observer"), "{}", stderr(&o));
    }
}
