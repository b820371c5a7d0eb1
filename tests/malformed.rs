//! Malformed input beyond the schema: valid targets and command lines mutated at random
//! (truncated, retyped, NaN and ±inf, huge and tiny numbers, deep nesting, a huge `n`,
//! unknown flags). Whatever comes in, the tool never panics, exits only with 0 or 2, and
//! does so in bounded time and memory: each run is killed after `LIMIT` and runs under an
//! address-space limit of 4 GB, so a hang or a runaway allocation fails the test.
//!
//! 10 000 cases by default, in two properties of 5 000 that run side by side
//! (`PROPTEST_CASES` raises each).

mod common;

use std::io::Read;
use std::process::Stdio;
use std::time::{Duration, Instant};

use common::*;
use proptest::prelude::*;

const LIMIT: Duration = Duration::from_secs(60);

/// The texts of the shipped targets.
fn bases() -> Vec<String> {
    target_files()
        .iter()
        .map(|p| std::fs::read_to_string(p).unwrap())
        .collect()
}

/// Replacements for a number or a value: other types, non-numbers, extremes.
const VALUES: &[&str] = &[
    "NaN",
    "Infinity",
    "-Infinity",
    "nan",
    "1e999",
    "-1e999",
    "1e-320",
    "1e308",
    "-1e308",
    "-0",
    "0",
    "-1",
    "1e6",
    "99999999999999999999",
    "0.000000000000000000001",
    "\"3\"",
    "\"\"",
    "null",
    "true",
    "[]",
    "{}",
    "[1]",
    "[[0, 0], [0, 0]]",
    "{\"min\": [0], \"max\": [1]}",
];

const FLAGS: &[&[&str]] = &[
    &["--bogus"],
    &["-x"],
    &["--seed", "-1"],
    &["--seed", "nan"],
    &["--seed", "18446744073709551616"],
    &["--moments", "0"],
    &["--moments", "99999999999999999999"],
    &["--moments", "3"],
    &["--horizon", "inf"],
    &["--horizon", "-5"],
    &["--horizon", "nan"],
    &["--horizon", "0"],
    &["--starts", "0"],
    &["--starts", "-3"],
    &["--safety-radius", "nan"],
    &["--safety-radius", "0.01"],
    &["--safety-radius", "-1"],
    &["--no-safety"],
    &["--max-speed", "0"],
    &["--safety-gain", "inf"],
    &["--samples", "0"],
    &["--samples", "3"],
    &["--integrator", "foo"],
    &["--integrator", "dopri5"],
    &["--cost", "eigen"],
    &["--cost", "nope"],
    &["--keep", "0"],
    &["--epsilon", "0"],
    &["--tolerance", "-1"],
    &["--json"],
    &["--from", "/nonexistent/start.json"],
    &["--out", "/proc/spectral-design-forbidden"],
    &["--seeds", "5..1"],
    &["--seeds", "a..b"],
    &["--seeds", "1..2"],
    &[""],
    &["--"],
];

#[derive(Debug, Clone)]
enum Mutation {
    Truncate(usize),
    Value(usize, usize),
    Nest(usize, usize),
    Field(usize, usize),
    Delete(usize),
    Duplicate(usize, usize),
    None,
}

fn mutation() -> impl Strategy<Value = Mutation> {
    prop_oneof![
        any::<usize>().prop_map(Mutation::Truncate),
        (any::<usize>(), 0..VALUES.len()).prop_map(|(a, b)| Mutation::Value(a, b)),
        (any::<usize>(), 1usize..400).prop_map(|(a, b)| Mutation::Nest(a, b)),
        (0usize..10, 0..VALUES.len()).prop_map(|(a, b)| Mutation::Field(a, b)),
        any::<usize>().prop_map(Mutation::Delete),
        (any::<usize>(), 1usize..60).prop_map(|(a, b)| Mutation::Duplicate(a, b)),
        Just(Mutation::None),
    ]
}

/// Byte offsets of the starts of numbers in `text`.
fn number_starts(text: &str) -> Vec<usize> {
    let b = text.as_bytes();
    (0..b.len())
        .filter(|&i| {
            (b[i].is_ascii_digit() || b[i] == b'-')
                && (i == 0 || !(b[i - 1].is_ascii_alphanumeric() || b[i - 1] == b'.'))
        })
        .collect()
}

fn number_end(text: &str, start: usize) -> usize {
    let b = text.as_bytes();
    let mut i = start + 1;
    while i < b.len() && (b[i].is_ascii_digit() || b"+-.eE".contains(&b[i])) {
        i += 1;
    }
    i
}

/// The char boundary at or before `i`.
fn boundary(text: &str, i: usize) -> usize {
    let mut i = i.min(text.len());
    while !text.is_char_boundary(i) {
        i -= 1;
    }
    i
}

fn apply(text: &str, m: &Mutation) -> String {
    let len = text.len().max(1);
    match *m {
        Mutation::Truncate(at) => text[..boundary(text, at % len)].to_string(),
        Mutation::Value(at, v) => {
            let starts = number_starts(text);
            if starts.is_empty() {
                return text.to_string();
            }
            let s = starts[at % starts.len()];
            let e = number_end(text, s);
            format!("{}{}{}", &text[..s], VALUES[v], &text[e..])
        }
        Mutation::Nest(at, depth) => {
            let starts = number_starts(text);
            if starts.is_empty() {
                return text.to_string();
            }
            let s = starts[at % starts.len()];
            let e = number_end(text, s);
            format!(
                "{}{}{}{}{}",
                &text[..s],
                "[".repeat(depth),
                &text[s..e],
                "]".repeat(depth),
                &text[e..]
            )
        }
        Mutation::Field(which, v) => {
            let fields = [
                "n",
                "dim",
                "c",
                "metric",
                "spacing",
                "moments",
                "eigenvalues",
                "workspace",
                "tolerance",
                "moments_to_match",
            ];
            let field = fields[which % fields.len()];
            let value = if field == "n" && v % 2 == 0 {
                "1000000"
            } else {
                VALUES[v]
            };
            // Add (or, by the duplicate key, replace) the field at the front.
            match text.find('{') {
                Some(k) => format!("{}{{\"{field}\": {value}, {}", &text[..k], &text[k + 1..]),
                None => text.to_string(),
            }
        }
        Mutation::Delete(at) => {
            let i = boundary(text, at % len);
            let j = boundary(text, (i + 1).min(text.len()));
            let j = if j == i {
                (i + 1..=text.len())
                    .find(|&k| text.is_char_boundary(k))
                    .unwrap_or(text.len())
            } else {
                j
            };
            format!("{}{}", &text[..i], &text[j..])
        }
        Mutation::Duplicate(at, width) => {
            let i = boundary(text, at % len);
            let j = boundary(text, (i + width).min(text.len()));
            format!("{}{}", &text[..j], &text[i..])
        }
        Mutation::None => text.to_string(),
    }
}

/// Whether a mutated target is small enough for the commands that design or move robots
/// to finish quickly (a valid 5000-robot target is legitimate input, but its design
/// takes minutes; such targets are checked instead).
fn small(text: &str) -> bool {
    let Ok(v) = serde_json::from_str::<serde_json::Value>(text) else {
        return true;
    };
    let count = |key: &str| v.get(key).and_then(|a| a.as_array()).map_or(0, Vec::len);
    v.get("n").and_then(|n| n.as_u64()).is_none_or(|n| n <= 20)
        && count("formation") <= 20
        && count("eigenvalues") <= 20
}

/// Runs the binary with a time limit and a 4 GB address-space limit; returns the exit
/// code (None if killed by a signal) and stderr.
///
/// The limit is set between fork and exec, and the wait ends when the child does
/// (`wait-timeout`). A shell that ran `ulimit -v` first and a 2 ms polling loop took a
/// quarter of this suite's time, whose cases mostly end within 10 ms: 95 s before, 70 s
/// after, on the same host in the same minutes.
fn run_bounded(args: &[String]) -> (Option<i32>, String, Duration) {
    use std::os::unix::process::CommandExt;
    use wait_timeout::ChildExt;
    let clock = Instant::now();
    let mut command = std::process::Command::new(env!("CARGO_BIN_EXE_spectral-design"));
    command
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    // SAFETY: only setrlimit, async-signal-safe, runs in the child before exec.
    unsafe {
        command.pre_exec(|| {
            // `ulimit -v 4000000`: 4 000 000 KiB, soft and hard.
            let limit = libc::rlimit {
                rlim_cur: 4_000_000 * 1024,
                rlim_max: 4_000_000 * 1024,
            };
            if libc::setrlimit(libc::RLIMIT_AS, &limit) == 0 {
                Ok(())
            } else {
                Err(std::io::Error::last_os_error())
            }
        });
    }
    let mut child = command.spawn().expect("binary runs");
    // Stderr is a line or two; the pipe's buffer holds it until the child has ended.
    match child.wait_timeout(LIMIT).unwrap() {
        Some(status) => {
            let mut err = String::new();
            child
                .stderr
                .take()
                .unwrap()
                .read_to_string(&mut err)
                .unwrap();
            (status.code(), err, clock.elapsed())
        }
        None => {
            child.kill().unwrap();
            let _ = child.wait();
            panic!("{args:?} ran longer than {LIMIT:?}");
        }
    }
}

/// The cases, with shrinking capped: each shrink step of a case that ran into `LIMIT`
/// takes `LIMIT` again, and CI once spent 75 minutes shrinking one.
fn config() -> proptest::test_runner::Config {
    let mut config = property_cases(5_000);
    config.max_shrink_time = 300_000;
    config
}

/// One fuzz case: a shipped target mutated, a command and flags; the run must exit 0 or 2
/// with at most one line on stderr, without a panic, in bounded time.
fn fuzz_case(
    base: prop::sample::Index,
    mutations: &[Mutation],
    command: usize,
    flags: &[usize],
) -> Result<(), TestCaseError> {
    let bases = bases();
    let mut text = bases[base.index(bases.len())].clone();
    for m in mutations {
        text = apply(&text, m);
    }
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("t.json");
    std::fs::write(&file, &text).unwrap();
    let file = file.to_string_lossy().into_owned();
    // The commands that design or move robots get small budgets, and only targets
    // small enough to finish quickly.
    let command = if small(&text) { command } else { 0 };
    let mut args: Vec<String> = match command {
        0 => vec!["check".into(), file],
        1 => vec!["optimize".into(), file, "--starts".into(), "2".into()],
        2 => vec!["flow".into(), file, "--horizon".into(), "5".into()],
        3 => vec![
            file,
            "--horizon".into(),
            "5".into(),
            "--starts".into(),
            "2".into(),
        ],
        _ => vec![
            "sweep".into(),
            file,
            "--seeds".into(),
            "1..2".into(),
            "--horizon".into(),
            "5".into(),
            "--starts".into(),
            "2".into(),
        ],
    };
    // A valid target is legitimate input, and its flow may legitimately take the
    // million-step default: Dopri5 needs 920 000 steps (58 s) for rgg10's seed-2 flow at
    // horizon 5 (and 27 s at horizon 0.5), which once ran past `LIMIT` here. The step
    // limit bounds every flow's work instead; the fuzzed flags follow it. 5 000, not
    // 50 000: a filtered step solves three or four QPs, and grid9-spaced with one
    // eigenvalue far out of reach (-7, -4824 or -8137 spliced into its list) has its robots
    // jammed against the filter at radius 0.01, where BDF steps of 2·10⁻⁴ cost 1.5 ms each:
    // 50 000 steps took 34 to 83 s (flow --horizon 5 --safety-radius 0.01), past `LIMIT`
    // under load, with nothing wrong. 5 000 end such a run in a few seconds.
    if command >= 2 {
        args.extend(["--max-steps".to_string(), "5000".to_string()]);
    }
    for f in flags {
        args.extend(FLAGS[*f].iter().map(|s| s.to_string()));
    }
    // Dopri5 is the slow comparison method on these stiff flows, and with the safety
    // filter it solves a QP per evaluation: the pipeline on rgg10 with both takes over
    // 100 s (46 000 steps, 400 000 QPs) without anything being wrong. The explicit
    // integrator is fuzzed with the filter off (a `--safety-radius` flag next to it
    // becomes a usage error, which is fuzzed too).
    let explicit = flags
        .iter()
        .any(|f| FLAGS[*f] == ["--integrator", "dopri5"]);
    if explicit && command >= 3 {
        args.push("--no-safety".into());
    }
    let (code, err, _) = run_bounded(&args);
    prop_assert!(!err.contains("panicked"), "{args:?}\n{text}\n{err}");
    prop_assert!(
        code == Some(0) || code == Some(2),
        "exit {code:?}: {args:?}\n{text}\n{err}"
    );
    if code == Some(2) {
        let lines: Vec<&str> = err.trim_end().lines().collect();
        prop_assert!(
            lines.len() == 1 && lines[0].starts_with("error: "),
            "{args:?}\n{err}"
        );
    }
    Ok(())
}

// Two properties of the same cases, so that the two halves of the 10 000 run on two cores
// at once (each spawns the binary per case; a single property runs its cases one by one).
proptest! {
    #![proptest_config(config())]

    #[test]
    fn mutated_targets_and_arguments_exit_0_or_2_without_panicking(
        base in any::<prop::sample::Index>(),
        mutations in prop::collection::vec(mutation(), 1..3),
        command in 0usize..5,
        flags in prop::collection::vec(0..FLAGS.len(), 0..3),
    ) {
        fuzz_case(base, &mutations, command, &flags)?;
    }

    #[test]
    fn mutated_targets_and_arguments_exit_0_or_2_without_panicking_again(
        base in any::<prop::sample::Index>(),
        mutations in prop::collection::vec(mutation(), 1..3),
        command in 0usize..5,
        flags in prop::collection::vec(0..FLAGS.len(), 0..3),
    ) {
        fuzz_case(base, &mutations, command, &flags)?;
    }
}

#[test]
fn deep_nesting_and_huge_n_are_refused_quickly() {
    let dir = tempfile::tempdir().unwrap();
    let deep = dir.path().join("deep.json");
    std::fs::write(
        &deep,
        format!("{}{}", "[".repeat(100_000), "]".repeat(100_000)),
    )
    .unwrap();
    let huge = dir.path().join("huge.json");
    std::fs::write(
        &huge,
        r#"{"dim": 3, "c": 1, "metric": "l1", "n": 1000000, "moments": [0, 2, 1]}"#,
    )
    .unwrap();
    for f in [&deep, &huge] {
        let (code, err, took) = run_bounded(&["check".into(), f.to_string_lossy().into_owned()]);
        assert_eq!(code, Some(2), "{err}");
        assert!(took < Duration::from_secs(5), "{took:?}");
    }
}
