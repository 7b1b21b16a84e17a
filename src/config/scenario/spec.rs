//! A scenario file's tables turned into the core's `RunSpec`: the robot and its truth
//! (the keys each robot kind lacks refused by name), the sensors, the motion, the
//! controller, the estimators, events, faults and the settle rule.

use super::*;

fn invalid(field: &str, reason: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        field: field.to_owned(),
        reason: reason.into(),
    }
}

fn robot_with(
    base: &Robot,
    tip_mass_kg: Option<f64>,
    sensors: &[String],
) -> Result<Robot, ConfigError> {
    let mut spec = base.spec().clone();
    if let Some(m) = tip_mass_kg {
        spec.tip.mass_kg = m;
    }
    if !sensors.is_empty() {
        let mut chosen = Vec::with_capacity(sensors.len());
        for id in sensors {
            let s = base.sensors().iter().find(|s| &s.id == id).ok_or_else(|| {
                let known: Vec<&str> = base.sensors().iter().map(|s| s.id.as_str()).collect();
                invalid(
                    "sensors",
                    format!(
                        "no sensor '{id}' on the robot (known: {})",
                        known.join(", ")
                    ),
                )
            })?;
            chosen.push(s.clone());
        }
        spec.sensors = chosen;
    }
    Ok(Robot::new(spec)?)
}

/// Parses a scenario document; robot paths resolve against `base_dir`.
pub fn parse_scenario(
    text: &str,
    format: Format,
    base_dir: &Path,
) -> Result<(ScenarioConfig, RunSpec), ConfigError> {
    let c: ScenarioConfig = parse_document(text, format)?;
    let path = base_dir.join(&c.robot);
    let robot_text = std::fs::read_to_string(&path)
        .map_err(|e| invalid("robot", format!("cannot read {}: {e}", path.display())))?;
    let base = parse_any_robot(&robot_text, Format::from_path(&path))?;
    let spec = scenario_spec(&c, &base)?;
    Ok((c, spec))
}

/// `sensors` of the robot's, by id, in the scenario's order (all when none are named).
fn chosen_sensors(known: &[SensorSpec], ids: &[String]) -> Result<Vec<SensorSpec>, ConfigError> {
    if ids.is_empty() {
        return Ok(known.to_vec());
    }
    ids.iter()
        .map(|id| {
            known.iter().find(|s| &s.id == id).cloned().ok_or_else(|| {
                let names: Vec<&str> = known.iter().map(|s| s.id.as_str()).collect();
                invalid(
                    "sensors",
                    format!(
                        "no sensor '{id}' on the robot (known: {})",
                        names.join(", ")
                    ),
                )
            })
        })
        .collect()
}

/// The truth of scenario `c` on robot `base`: its sensors, payload or value, damping and,
/// for a chain, its elbow. The `[truth]` keys a kind lacks are refused by name: a link and a
/// chain take `tip_mass_kg` (and `cart_damping_n_s_m`), an imported or state-space robot
/// `value` of its parameter, a chain alone its elbow keys and `modes_per_link`.
fn truth_of(c: &ScenarioConfig, base: &AnyRobot) -> Result<Truth, ConfigError> {
    let t = &c.truth;
    let sensor_ids = c.sensors.clone().unwrap_or_default();
    let (kind, by_value) = match base {
        AnyRobot::Link(_) => ("link", false),
        AnyRobot::Modal(_) => ("modal", true),
        AnyRobot::Chain(_) => ("chain", false),
        AnyRobot::StateSpace(_) => ("state_space", true),
    };
    let chain = matches!(base, AnyRobot::Chain(_));
    let lacking = [
        (by_value && t.tip_mass_kg.is_some(), "tip_mass_kg"),
        (
            by_value && t.cart_damping_n_s_m.is_some(),
            "cart_damping_n_s_m",
        ),
        (!by_value && t.value.is_some(), "value"),
        (!chain && t.elbow_deg.is_some(), "elbow_deg"),
        (!chain && t.elbow_to_deg.is_some(), "elbow_to_deg"),
        (!chain && t.elbow_period_s.is_some(), "elbow_period_s"),
        (!chain && t.joints.is_some(), "joints"),
        (!chain && t.modes_per_link.is_some(), "modes_per_link"),
    ];
    if let Some((_, key)) = lacking.iter().find(|(given, _)| *given) {
        let truth = if by_value {
            "`value` of its parameter"
        } else {
            "tip_mass_kg"
        };
        return Err(invalid(
            &format!("truth.{key}"),
            format!("not for a {kind} robot (its truth is {truth})"),
        ));
    }
    if by_value && !c.events.is_empty() {
        return Err(invalid(
            "events",
            match base {
                AnyRobot::Modal(_) => {
                    "an imported modal robot's sets have their own modal coordinates, so a payload change cannot carry its state over"
                }
                _ => "a state-space robot's parameter stays at [truth] value for the run",
            },
        ));
    }
    match base {
        AnyRobot::Link(robot) => link_truth(t, robot, &sensor_ids),
        AnyRobot::Modal(robot) => {
            let mut spec = robot.spec().clone();
            spec.sensors = chosen_sensors(robot.sensors(), &sensor_ids)?;
            let robot = ModalRobot::new(spec)?;
            let value = t
                .value
                .unwrap_or_else(|| ModelSource::Imported(robot.clone()).reference_value());
            robot
                .model_at(value)
                .map_err(|e| invalid("truth.value", e.to_string()))?;
            Ok(Truth::Imported { robot, value })
        }
        AnyRobot::Chain(robot) => chain_truth(t, robot, &sensor_ids),
        AnyRobot::StateSpace(robot) => {
            let robot = if sensor_ids.is_empty() {
                robot.clone()
            } else {
                robot
                    .with_outputs(&sensor_ids)
                    .map_err(|e| invalid("sensors", e.to_string()))?
            };
            if robot.spec().tip_position.is_none() {
                return Err(invalid(
                    "robot",
                    "a state-space robot needs its tip_position (a row over the states) to be simulated",
                ));
            }
            let value = t.value.unwrap_or(robot.values()[0]);
            robot
                .at(value)
                .map_err(|e| invalid("truth.value", e.to_string()))?;
            Ok(Truth::StateSpace { robot, value })
        }
    }
}

/// A link robot's truth: its payload, sensors and (a gantry's) cart damping.
fn link_truth(t: &TruthConfig, robot: &Robot, sensor_ids: &[String]) -> Result<Truth, ConfigError> {
    let mut truth = robot_with(robot, t.tip_mass_kg, sensor_ids)?;
    if let Some(d) = t.cart_damping_n_s_m {
        let mut s = truth.spec().clone();
        set_cart_damping(&mut s.drive, d)?;
        truth = Robot::new(s)?;
    }
    Ok(Truth::Link(truth))
}

/// `truth.cart_damping_n_s_m` on a drive: a cart's, refused for a hub.
fn set_cart_damping(
    drive: &mut flexstate_core::model::DriveSpec,
    value: f64,
) -> Result<(), ConfigError> {
    match drive {
        flexstate_core::model::DriveSpec::Gantry {
            cart_damping_n_s_m, ..
        } => {
            *cart_damping_n_s_m = value;
            Ok(())
        }
        flexstate_core::model::DriveSpec::Rotary { .. } => Err(invalid(
            "truth.cart_damping_n_s_m",
            "only a robot on a cart has a cart damper",
        )),
    }
}

/// A chain's truth: its payload, sensors, cart damping, modes per link and elbow motion.
fn chain_truth(
    t: &TruthConfig,
    robot: &ChainRobot,
    sensor_ids: &[String],
) -> Result<Truth, ConfigError> {
    let mut spec = robot.spec().clone();
    spec.sensors = chosen_sensors(robot.sensors(), sensor_ids)?;
    if let Some(m) = t.tip_mass_kg {
        spec.tip.mass_kg = m;
    }
    if let Some(d) = t.cart_damping_n_s_m {
        set_cart_damping(&mut spec.drive, d)?;
    }
    let robot = ChainRobot::new(spec)?;
    let file_pose = robot.pose_rad();
    let elbow_keys =
        t.elbow_deg.is_some() || t.elbow_to_deg.is_some() || t.elbow_period_s.is_some();
    let joints = match &t.joints {
        Some(_) if elbow_keys => {
            return Err(invalid(
                "truth.joints",
                "give the elbow_* keys (the first joint) or [[truth.joints]] (every joint), not both",
            ));
        }
        Some(js) if js.len() != file_pose.len() => {
            return Err(invalid(
                "truth.joints",
                format!(
                    "{} tables for a chain with {} joint(s): one per joint, base outward",
                    js.len(),
                    file_pose.len()
                ),
            ));
        }
        Some(js) => js
            .iter()
            .zip(&file_pose)
            .enumerate()
            .map(|(i, (j, &file))| {
                joint_motion(file, j, &|k: &str| format!("truth.joints[{i}].{k}"))
            })
            .collect::<Result<Vec<_>, _>>()?,
        None => {
            let elbow = JointMotionConfig {
                deg: t.elbow_deg,
                to_deg: t.elbow_to_deg,
                period_s: t.elbow_period_s,
            };
            let mut joints: Vec<JointMotion> = file_pose
                .iter()
                .map(|&a| JointMotion {
                    from_rad: a,
                    to_rad: a,
                    period_s: None,
                })
                .collect();
            if let (Some(first), Some(&file)) = (joints.first_mut(), file_pose.first()) {
                *first = joint_motion(file, &elbow, &|k: &str| format!("truth.elbow_{k}"))?;
            }
            joints
        }
    };
    Ok(Truth::Chain {
        robot,
        modes_per_link: t.modes_per_link.unwrap_or(4),
        joints,
    })
}

/// One joint's motion over a run from its keys (named through `key`), starting at the
/// robot file's angle `file_rad` unless given.
fn joint_motion(
    file_rad: f64,
    j: &JointMotionConfig,
    key: &dyn Fn(&str) -> String,
) -> Result<JointMotion, ConfigError> {
    let from_rad = j.deg.map_or(file_rad, f64::to_radians);
    let period_s = match (j.to_deg, j.period_s) {
        (None, None) => None,
        (Some(_), Some(p)) if p.is_finite() && p > 0.0 => Some(p),
        (Some(_), Some(_)) => return Err(invalid(&key("period_s"), "must be positive")),
        (Some(_), None) => {
            return Err(invalid(&key("period_s"), "required with to_deg"));
        }
        (None, Some(_)) => {
            return Err(invalid(&key("to_deg"), "required with period_s"));
        }
    };
    let to_rad = j.to_deg.map_or(from_rad, f64::to_radians);
    if !(from_rad.is_finite() && to_rad.is_finite()) {
        return Err(invalid(&key("deg"), "must be finite"));
    }
    Ok(JointMotion {
        from_rad,
        to_rad,
        period_s,
    })
}

/// The parameter value estimator `e` believes: a payload for a link or chain, an imported
/// robot's `model_value`; the truth's by default.
fn model_value(e: &EstimatorConfig, truth: &Truth, field: &str) -> Result<f64, ConfigError> {
    let by_value = matches!(truth, Truth::Imported { .. } | Truth::StateSpace { .. });
    let (given, other, other_key) = if by_value {
        (e.model_value, e.model_tip_mass_kg, "model_tip_mass_kg")
    } else {
        (e.model_tip_mass_kg, e.model_value, "model_value")
    };
    if other.is_some() {
        return Err(invalid(
            &format!("{field}.{other_key}"),
            if by_value {
                "an imported or state-space robot's estimator believes model_value of its parameter"
            } else {
                "a link or chain robot's estimator believes model_tip_mass_kg"
            },
        ));
    }
    Ok(given.unwrap_or_else(|| truth.value()))
}

/// The run of scenario `c` on robot `base` (the scenario's `robot` already resolved: a file
/// for the CLI, a stored robot for `POST /api/v1/simulations`).
pub fn scenario_spec(c: &ScenarioConfig, base: &AnyRobot) -> Result<RunSpec, ConfigError> {
    let truth = truth_of(c, base)?;
    if truth.sensor_ids().is_empty() {
        return Err(invalid("sensors", "the run needs at least one sensor"));
    }
    if !(1..=100).contains(&c.motion.repeat) {
        return Err(invalid("motion.repeat", "allowed 1..=100"));
    }
    let legs: Vec<Leg> = (0..c.motion.repeat)
        .flat_map(|_| {
            c.motion.waypoints.iter().map(|w| Leg {
                target: w.target,
                dwell_s: w.dwell_s,
            })
        })
        .collect();
    let motion = Cycle::new(
        c.motion.start,
        &legs,
        c.motion.max_velocity,
        c.motion.acceleration,
    )
    .map_err(|e| invalid("motion", e.to_string()))?;
    let mut estimators = Vec::with_capacity(c.estimators.len());
    for (i, e) in c.estimators.iter().enumerate() {
        let field = |f: &str| format!("estimators[{i}].{f}");
        let value = model_value(e, &truth, &format!("estimators[{i}]"))?;
        let input_std = e.input_std.unwrap_or(1e-4);
        let state_variance = e.state_variance.unwrap_or(1e-12);
        if e.bank.is_some() != (e.observer == ObserverKind::Bank) {
            return Err(invalid(
                &field("bank"),
                "a bank table is required with observer = \"bank\" and taken by no other",
            ));
        }
        let design = match e.observer {
            ObserverKind::Kalman => ObserverDesign::Kalman {
                input_std,
                state_variance,
            },
            ObserverKind::Poles => ObserverDesign::Poles {
                poles: e
                    .poles
                    .clone()
                    .ok_or_else(|| invalid(&field("poles"), "required for observer = \"poles\""))?,
            },
            ObserverKind::SlidingMode | ObserverKind::BoundaryLayerSlidingMode => {
                ObserverDesign::SlidingMode {
                    input_std,
                    state_variance,
                    rho: e.rho,
                    q_weight: e.q_weight.unwrap_or(1.0),
                    boundary_layer_sigmas: (e.observer == ObserverKind::BoundaryLayerSlidingMode)
                        .then(|| e.boundary_layer_sigmas.unwrap_or(3.0)),
                }
            }
            ObserverKind::Bank => {
                let mut bank = e.bank.clone().unwrap_or_default();
                for (given, key) in [
                    (e.input_std.is_some(), "input_std"),
                    (e.state_variance.is_some(), "state_variance"),
                    (bank.scheduling.is_some(), "bank.scheduling"),
                    (bank.report_weights, "bank.report_weights"),
                ] {
                    if given {
                        return Err(invalid(
                            &field(key),
                            "not for a scenario's bank: its noise is bank.input_std and bank.state_variance, its scheduling the [controller]'s, and weights are not reported",
                        ));
                    }
                }
                bank.scheduling = (c.controller.kind == ControllerKind::ScheduledLqr
                    && c.controller
                        .estimator
                        .as_deref()
                        .is_none_or(|name| name == e.name))
                .then_some(SchedulingConfig {
                    tip_acceleration_weight: c.controller.tip_acceleration_weight,
                    drive_position_weight: c.controller.drive_position_weight,
                    input_weight: c.controller.input_weight,
                });
                let bank_field = |f: &str| field(&format!("bank.{f}"));
                let spec = bank.to_spec(truth.sensor_ids().len(), MAX_MODELS, &bank_field)?;
                let poses = bank.pose_plan(&bank_field)?;
                match (&poses, &truth) {
                    (Some(_), t) if !matches!(t, Truth::Chain { .. }) => {
                        return Err(invalid(
                            &bank_field("poses_deg"),
                            "a bank is scheduled over pose on a chain robot only",
                        ));
                    }
                    (Some(p), Truth::Chain { joints, .. })
                        if p.joints_rad.len() != joints.len() =>
                    {
                        return Err(invalid(
                            &bank_field("poses_deg"),
                            format!(
                                "{} joint grid(s) for a chain with {} joint(s): one list of angles per joint",
                                p.joints_rad.len(),
                                joints.len()
                            ),
                        ));
                    }
                    _ => {}
                }
                ObserverDesign::Bank {
                    spec: Box::new(spec),
                    poses,
                }
            }
            ObserverKind::PayloadEkf => ObserverDesign::PayloadEkf {
                input_std: e.input_std.unwrap_or(1e-5),
                mass_std_per_sqrt_s: e.mass_std_per_sqrt_s.unwrap_or(1e-3),
                initial_mass_std_kg: e.initial_mass_std_kg.unwrap_or(0.1),
            },
        };
        let form = match e.form {
            FormKind::Current => ObserverForm::Current,
            FormKind::Prediction => ObserverForm::Prediction,
        };
        estimators.push(EstimatorSpec {
            name: e.name.clone(),
            model: truth.description(),
            value,
            design,
            form,
        });
    }
    // The estimator an LQR reads: the one named, or the first.
    let control_estimator = || match &c.controller.estimator {
        Some(name) => c
            .estimators
            .iter()
            .position(|e| &e.name == name)
            .ok_or_else(|| {
                invalid(
                    "controller.estimator",
                    format!("no estimator named '{name}'"),
                )
            }),
        None => Ok(0),
    };
    let controller = match c.controller.kind {
        ControllerKind::OpenLoop => Controller::OpenLoop,
        ControllerKind::Lqr => Controller::Lqr {
            tip_acceleration_weight: c.controller.tip_acceleration_weight.unwrap_or(1.0),
            drive_position_weight: c.controller.drive_position_weight.unwrap_or(1e4),
            input_weight: c.controller.input_weight.unwrap_or(1e2),
            estimator: control_estimator()?,
        },
        ControllerKind::ScheduledLqr => Controller::ScheduledLqr {
            estimator: control_estimator()?,
        },
        ControllerKind::Pid => Controller::Pid {
            kp: c.controller.kp.unwrap_or(0.0),
            ki: c.controller.ki.unwrap_or(0.0),
            kd: c.controller.kd.unwrap_or(0.0),
        },
    };
    let shaper = match &c.motion.shaper {
        Some(s) => {
            let kind = match s.kind {
                ShaperName::Zv => ShaperKind::Zv,
                ShaperName::Zvd => ShaperKind::Zvd,
                ShaperName::Ei => ShaperKind::Ei,
            };
            let (Some(first), Description::Modal(source)) =
                (estimators.first(), truth.description())
            else {
                return Err(invalid(
                    "motion.shaper",
                    "shapes the reference for a modal model's mode: a state-space robot has no labelled modes",
                ));
            };
            let modal = source.model_at(first.value)?;
            let mode = modal
                .frequencies()
                .iter()
                .find(|f| f.label.key() == s.mode)
                .copied()
                .ok_or_else(|| {
                    let known: Vec<String> = modal.labels().iter().map(ModeLabel::key).collect();
                    invalid(
                        "motion.shaper.mode",
                        format!("no mode '{}' (known: {})", s.mode, known.join(", ")),
                    )
                })?;
            let zeta = mode.damping_ratio.unwrap_or(0.0).clamp(0.0, 0.99);
            Some(
                InputShaper::new(kind, std::f64::consts::TAU * mode.undamped_hz, zeta)
                    .map_err(|e| invalid("motion.shaper", e.to_string()))?,
            )
        }
        None => None,
    };
    let mut sensor_faults = Vec::with_capacity(c.sensor_faults.len());
    for (i, f) in c.sensor_faults.iter().enumerate() {
        let field = |name: &str| format!("sensor_faults[{i}].{name}");
        let sensor = truth
            .sensor_ids()
            .iter()
            .position(|s| *s == f.sensor)
            .ok_or_else(|| {
                invalid(
                    &field("sensor"),
                    format!("'{}' is not one of the run's sensors", f.sensor),
                )
            })?;
        let value = || {
            f.value.ok_or_else(|| {
                invalid(
                    &field("value"),
                    "required for kind = \"stuck\" and \"bias\"",
                )
            })
        };
        let kind = match f.kind {
            FaultName::Dead => SensorFaultKind::Dead,
            FaultName::Stuck => SensorFaultKind::Stuck(value()?),
            FaultName::Bias => SensorFaultKind::Bias(value()?),
        };
        sensor_faults.push(SensorFault {
            sensor,
            from_s: f.from_s,
            kind,
        });
    }
    let spec = RunSpec {
        truth,
        sample_rate_hz: c.sample_rate_hz,
        substeps: c.substeps,
        noise: SensorNoise {
            enabled: c.noise.enabled,
            encoder_resolution: c.noise.encoder_resolution,
            seed: c.noise.seed,
        },
        motion,
        shaper,
        controller,
        estimators,
        events: c
            .events
            .iter()
            .map(|e| PayloadEvent {
                t_s: e.t_s,
                tip_mass_kg: e.tip_mass_kg,
            })
            .collect(),
        sensor_faults,
        settle_window_s: c.settle.window_s,
        settle_tolerance_m_s2: c.settle.tolerance_m_s2,
    };
    Ok(spec)
}
