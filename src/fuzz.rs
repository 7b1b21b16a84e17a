//! Fuzz harnesses on stable Rust (issue 17; cargo-fuzz needs nightly): a mutational fuzzer
//! over a seed corpus for each input a client controls — robot, bank and scenario
//! documents (TOML and JSON) and the gRPC frame decoder with the run machine behind it.
//! Each target runs for `FLEXSTATE_FUZZ_SECONDS` (default 2) from a fixed seed, so a
//! failure is reproducible: the panic report names the target, the iteration's seed and
//! the input. The property is the service's promise for bad input: a precise error or a
//! result, never a panic.
//!
//! Mutations (1–8 per input, on the seed or on an earlier mutant): delete, duplicate or
//! swap a span, insert bytes or a token that parsers and numerics find hard (`nan`,
//! `1e308`, `-0`, `"`, `[[`, a huge integer), flip a bit, cut the input short.
//!
//! What it does not do: coverage guidance (no instrumentation on stable), or fuzz the
//! numerical core's designs directly (they run behind these parsers' validation, which is
//! what a client reaches).

#![cfg(test)]

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::time::{Duration, Instant};

use flexstate_core::estimate::bank::{Bank, BuildWhenDue};
use prost::Message;

use crate::config::bank::BankConfig;
use crate::config::scenario::{ScenarioConfig, scenario_spec};
use crate::config::{Format, parse_document, parse_robot};
use crate::grpc::proto;
use crate::grpc::proto::client_frame::Frame as In;
use crate::metrics::Metrics;
use crate::service::machine::{MachineSettings, RunMachine};

/// SplitMix64: a small, good-enough generator with a seed per iteration.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

const TOKENS: &[&[u8]] = &[
    b"nan",
    b"inf",
    b"-inf",
    b"1e308",
    b"-1e308",
    b"1e-320",
    b"-0",
    b"0",
    b"18446744073709551616",
    b"\"",
    b"[[",
    b"]]",
    b"{",
    b"}",
    b"=",
    b",",
    b"\n",
    b"[",
    b"]",
    b"true",
    b"null",
    b"\"\"",
    b"0.5..0.1:3",
    b"1..2:100000",
    b"\xff",
    b"\xe2\x82",
];

/// Numbers a validated field should refuse or survive.
const NUMBERS: &[&str] = &[
    "0",
    "-0.0",
    "1",
    "-1",
    "2",
    "3",
    "1e-12",
    "1e-300",
    "5e-324",
    "1e12",
    "1e308",
    "-1e308",
    "0.001",
    "0.999",
    "100000",
    "4294967296",
    "9223372036854775807",
    "-9223372036854775808",
    "18446744073709551615",
    "nan",
    "inf",
    "0.5",
    "20000",
];

/// Replaces the number around byte `at` (a run of digits, signs, dots and exponents) with
/// one of [`NUMBERS`]; the document usually still parses, so validation is what is fuzzed.
fn replace_number(rng: &mut Rng, input: &mut Vec<u8>) {
    let is_num = |b: u8| b.is_ascii_digit() || matches!(b, b'.' | b'-' | b'+' | b'e' | b'E');
    let starts: Vec<usize> = (0..input.len())
        .filter(|&i| input[i].is_ascii_digit() && (i == 0 || !is_num(input[i - 1])))
        .collect();
    if starts.is_empty() {
        return;
    }
    let a = starts[rng.below(starts.len())];
    let b = (a..input.len())
        .find(|&i| !is_num(input[i]))
        .unwrap_or(input.len());
    let n = NUMBERS[rng.below(NUMBERS.len())];
    input.splice(a..b, n.bytes());
}

fn mutate(rng: &mut Rng, input: &mut Vec<u8>) {
    // Mostly one or two mutations: a document that still parses reaches the validation.
    let count = if rng.below(4) == 0 {
        1 + rng.below(8)
    } else {
        1 + rng.below(2)
    };
    for _ in 0..count {
        if rng.below(2) == 0 {
            replace_number(rng, input);
            continue;
        }
        let len = input.len();
        let at = rng.below(len + 1);
        let span = (1 + rng.below(16)).min(len - at.min(len));
        match rng.below(7) {
            0 if span > 0 => {
                input.drain(at..at + span);
            }
            1 if span > 0 => {
                let copy = input[at..at + span].to_vec();
                let to = rng.below(len + 1);
                input.splice(to..to, copy);
            }
            2 => {
                let t = TOKENS[rng.below(TOKENS.len())];
                input.splice(at..at, t.iter().copied());
            }
            3 if len > 0 => {
                let i = rng.below(len);
                input[i] ^= 1 << rng.below(8);
            }
            4 => input.truncate(at),
            5 => {
                let bytes: Vec<u8> = (0..1 + rng.below(8)).map(|_| rng.next() as u8).collect();
                input.splice(at..at, bytes);
            }
            _ if span > 0 => {
                // Replace a span with a token (a number becomes an absurd one, a key breaks).
                let t = TOKENS[rng.below(TOKENS.len())];
                input.splice(at..at + span, t.iter().copied());
            }
            _ => {}
        }
    }
    input.truncate(64 << 10);
}

/// Feeds mutants of `corpus` to `target` for the time budget; a panic fails the test,
/// naming the seed and the input. `target` says whether the input got past parsing (the
/// report counts them: a harness whose mutants never parse tests little).
fn fuzz(name: &str, corpus: &[Vec<u8>], mut target: impl FnMut(&[u8]) -> bool) {
    let seconds: f64 = std::env::var("FLEXSTATE_FUZZ_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(2.0);
    let deadline = Instant::now() + Duration::from_secs_f64(seconds);
    let (mut iterations, mut parsed) = (0u64, 0u64);
    let mut pool: Vec<Vec<u8>> = corpus.to_vec();
    let watchdog = Watchdog::start(name);
    while Instant::now() < deadline {
        let seed = 0x5eed_0000 ^ iterations;
        let mut rng = Rng(seed);
        let mut input = pool[rng.below(pool.len())].clone();
        mutate(&mut rng, &mut input);
        watchdog.arm(&input);
        let outcome = catch_unwind(AssertUnwindSafe(|| target(&input)));
        watchdog.disarm();
        let Ok(deep) = outcome else {
            panic!(
                "fuzz target {name}: iteration {iterations} (seed {seed:#x}) panicked on {} bytes: {:?}",
                input.len(),
                String::from_utf8_lossy(&input)
            );
        };
        parsed += u64::from(deep);
        // Mutants that parsed become parents: deeper mutations reach past the first parse
        // error.
        if deep && rng.below(4) == 0 {
            if pool.len() < 256 {
                pool.push(input);
            } else {
                let i = rng.below(pool.len());
                pool[i] = input;
            }
        }
        iterations += 1;
    }
    assert!(iterations > 0, "fuzz target {name} ran no iteration");
    assert!(parsed > 0, "fuzz target {name}: no mutant got past parsing");
    eprintln!(
        "fuzz target {name}: {iterations} inputs in {seconds} s ({parsed} past parsing), no panic"
    );
}

/// The longest one input may take: a request that long is a hang to a client.
const HANG: Duration = Duration::from_secs(10);

/// The input being run and since when.
type Running = std::sync::Mutex<Option<(Instant, Vec<u8>)>>;

/// Reports an input that runs past [`HANG`] and aborts (a hang cannot be unwound).
struct Watchdog {
    current: std::sync::Arc<Running>,
}

impl Watchdog {
    fn start(name: &str) -> Self {
        let current = std::sync::Arc::new(Running::new(None));
        let watched = std::sync::Arc::downgrade(&current);
        let name = name.to_owned();
        std::thread::spawn(move || {
            while let Some(c) = watched.upgrade() {
                if let Some((t, input)) = &*c.lock().unwrap_or_else(|p| p.into_inner())
                    && t.elapsed() > HANG
                {
                    eprintln!(
                        "fuzz target {name}: an input ran past {HANG:?} (a hang): {:?}",
                        String::from_utf8_lossy(input)
                    );
                    std::process::abort();
                }
                drop(c);
                std::thread::sleep(Duration::from_millis(200));
            }
        });
        Self { current }
    }

    fn arm(&self, input: &[u8]) {
        *self.current.lock().unwrap_or_else(|p| p.into_inner()) =
            Some((Instant::now(), input.to_vec()));
    }

    fn disarm(&self) {
        *self.current.lock().unwrap_or_else(|p| p.into_inner()) = None;
    }
}

fn examples(dir: &str, ext: &str) -> Vec<Vec<u8>> {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(dir);
    let mut out: Vec<Vec<u8>> = std::fs::read_dir(&root)
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == ext))
        .map(|p| std::fs::read(p).unwrap())
        .collect();
    out.sort();
    assert!(!out.is_empty(), "no seeds in {}", root.display());
    out
}

/// Both formats of each seed: the TOML file and its JSON.
fn with_json(toml_seeds: Vec<Vec<u8>>) -> Vec<Vec<u8>> {
    let mut out = toml_seeds.clone();
    for s in toml_seeds {
        let v: toml::Value = toml::from_str(std::str::from_utf8(&s).unwrap()).unwrap();
        out.push(serde_json::to_vec(&v).unwrap());
    }
    out
}

fn format_of(input: &[u8]) -> Format {
    if input.first() == Some(&b'{') {
        Format::Json
    } else {
        Format::Toml
    }
}

fn text(input: &[u8]) -> String {
    String::from_utf8_lossy(input).into_owned()
}

#[test]
fn robot_parser_never_panics() {
    fuzz("robot", &with_json(examples("examples", "toml")), |input| {
        let Ok(robot) = parse_robot(&text(input), format_of(input)) else {
            return false;
        };
        // What POST /robots does next: the model at 1 kHz.
        let _ = crate::config::ModelReport::build(&robot, Some(1000.0));
        true
    });
}

#[test]
fn bank_parser_never_panics() {
    let mut seeds = vec![crate::demo::DEMO_BANK_JSON.as_bytes().to_vec()];
    for s in examples("examples/scenarios", "toml") {
        let v: toml::Value = toml::from_str(std::str::from_utf8(&s).unwrap()).unwrap();
        if let Some(b) = v
            .get("estimators")
            .and_then(|e| e.as_array())
            .and_then(|a| a.iter().find_map(|e| e.get("bank")))
        {
            seeds.push(toml::to_string(b).unwrap().into_bytes());
            seeds.push(serde_json::to_vec(b).unwrap());
        }
    }
    assert!(seeds.len() > 4, "{} bank seeds", seeds.len());
    let robot = parse_robot(crate::demo::DEMO_ROBOT_TOML, Format::Toml).unwrap();
    fuzz("bank", &seeds, |input| {
        let Ok(b) = parse_document::<BankConfig>(&text(input), format_of(input)) else {
            return false;
        };
        // What POST /banks checks, then what a run's Start builds (small banks only: the
        // fuzzer is not a benchmark).
        if let Ok(spec) = b.checked_spec(robot.sensors().len(), 64) {
            let _ = Bank::new(&robot, spec, 1000.0, 0.0);
        }
        true
    });
}

#[test]
fn scenario_parser_never_panics() {
    // Every scenario against a link, an imported modal, a chain and a state-space robot.
    let bases: Vec<crate::config::AnyRobot> = [
        crate::demo::DEMO_ROBOT_TOML.to_owned(),
        std::fs::read_to_string("examples/modal/flashman-table10-modal.toml").unwrap(),
        std::fs::read_to_string("examples/chain/two-link.toml").unwrap(),
        std::fs::read_to_string("examples/state-space/two-mass.toml").unwrap(),
    ]
    .iter()
    .map(|t| crate::config::parse_any_robot(t, Format::Toml).unwrap())
    .collect();
    fuzz(
        "scenario",
        &with_json(examples("examples/scenarios", "toml")),
        |input| {
            let Ok(c) = parse_document::<ScenarioConfig>(&text(input), format_of(input)) else {
                return false;
            };
            for base in &bases {
                let _ = scenario_spec(&c, base);
            }
            true
        },
    );
}

/// A run machine on the demo robot and a two-model bank, as a stream's would be.
fn machine() -> RunMachine {
    let robot = parse_robot(crate::demo::DEMO_ROBOT_TOML, Format::Toml).unwrap();
    let sensor_ids: Vec<String> = robot.sensors().iter().map(|s| s.id.clone()).collect();
    let spec = BankConfig {
        candidates: "0.3,0.4".into(),
        ..Default::default()
    }
    .checked_spec(sensor_ids.len(), 10)
    .unwrap();
    let bank = Bank::new(&robot, spec, 1000.0, 0.0).unwrap();
    let settings = MachineSettings {
        sample_rate_hz: 1000.0,
        ranges: vec![40.0; sensor_ids.len()],
        sensor_ids,
        joint_count: 0,
        reply_every: 1,
        report_weights: false,
        chunk_samples: 100,
        warmup_samples: 10,
        resend_window: 1000,
    };
    RunMachine::new(
        settings,
        bank,
        Box::new(BuildWhenDue),
        std::sync::Arc::new(Metrics::new()),
    )
}

#[test]
fn frame_decoder_and_run_machine_never_panic() {
    let (frames, layout) = crate::demo::SimulatedCell::new(1000.0, 3)
        .map(|mut cell| {
            let layout = cell.sensor_layout();
            let samples: Vec<proto::Sample> = (0..20)
                .map(|_| cell.next_sample().unwrap().sample)
                .collect();
            let frames = vec![
                proto::ClientFrame {
                    frame: Some(In::Samples(proto::Samples {
                        first_seq: 0,
                        samples,
                    })),
                },
                proto::ClientFrame {
                    frame: Some(In::Event(proto::Event {
                        seq: 3,
                        kind: Some(proto::event::Kind::Marker(proto::Marker {
                            text: "move".into(),
                        })),
                    })),
                },
            ];
            (frames, layout)
        })
        .unwrap();
    let start = proto::ClientFrame {
        frame: Some(In::Start(proto::Start {
            robot_id: "flashman".into(),
            robot_revision: 0,
            bank_id: "payload".into(),
            bank_revision: 0,
            sample_rate_hz: 1000.0,
            sensor_layout: layout,
            label: "fuzz".into(),
            reply_every: 1,
            shadow_banks: Vec::new(),
        })),
    };
    let corpus: Vec<Vec<u8>> = frames
        .iter()
        .chain(std::iter::once(&start))
        .map(Message::encode_to_vec)
        .collect();
    let metrics = Metrics::new();
    let mut m = machine();
    let mut out = m.new_output();
    fuzz("frame", &corpus, |input| {
        let Ok(frame) = proto::ClientFrame::decode(input) else {
            return false;
        };
        // A refusal ends a real stream; here the machine takes the next input as if the
        // client had resumed, which reaches more of its states.
        match frame.frame {
            Some(In::Samples(s)) => {
                let _ = m.samples(s.first_seq, &s.samples, &mut out);
            }
            Some(In::Event(e)) => {
                if let Ok(e) = crate::grpc::convert::event(e, &metrics) {
                    let _ = m.event(e);
                }
            }
            Some(In::Start(s)) => {
                let _ = crate::grpc::convert::start(s);
            }
            _ => {}
        }
        m.flush(&mut out);
        out.replies.clear();
        out.chunks.clear();
        true
    });
}
