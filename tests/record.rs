//! Recordings in MCAP: `gecko sim`'s run.mcap read back by an implementation that is not
//! gecko's (the Python `mcap` package, tests/peers/mcap_check.py) and compared with
//! trace.csv; `gecko replay` of lockstep recordings (identical commands) and with a changed
//! gain (differences found); `gecko record` of a live stack, stopped by SIGTERM and by
//! `--duration-s`; bad files refused with a clear error.
//!
//! Needs python3 with `mcap` (tests/install-peers installs it). Without it the Python checks
//! print why and pass, except under tests/run or CI (`gecko_testkit::peers_required`): there
//! they fail, so the README's test command never skips them silently.

// Tests may unwrap (clippy.toml allows it inside #[test] only; the helpers here too).
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use gecko_testkit::{config_path, extending, gecko_exe, scratch, signal, Stack};
use serde_json::Value;

/// Whether python3 with `mcap` is there ([`gecko_testkit::have_python`]).
fn have_python_mcap(test: &str) -> bool {
    gecko_testkit::have_python(test, "import mcap.reader; print(mcap.__file__)", "mcap")
}

/// tests/peers/mcap_check.py on `file`, decoding the /state messages at `indexes`.
fn python_check(file: &Path, indexes: &[usize]) -> Value {
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("peers/mcap_check.py");
    let o = Command::new("python3")
        .arg(script)
        .arg(file)
        .args(indexes.iter().map(|i| i.to_string()))
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "mcap_check.py failed on {}: {}",
        file.display(),
        String::from_utf8_lossy(&o.stderr)
    );
    serde_json::from_slice(&o.stdout).unwrap()
}

fn gecko(args: &[&str]) -> Output {
    let o = Command::new(gecko_exe())
        .args(args)
        .env("NO_COLOR", "1")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!err.contains("panicked"), "gecko {args:?} panicked:\n{err}");
    o
}

fn text(o: &Output) -> String {
    format!(
        "{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// `gecko sim` of `config` into `out`; asserts it ran.
fn sim(config: &Path, out: &Path) {
    let o = gecko(&["sim", "--config", s(config), "--out", s(out), "--no-plots"]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
}

/// `gecko replay`: (exit code, replay.json, output).
fn replay(config: &Path, file: &Path, out: &Path) -> (Option<i32>, Value, String) {
    let o = gecko(&["replay", "--config", s(config), "--out", s(out), s(file)]);
    let report = std::fs::read_to_string(out.join("replay.json"))
        .map(|t| serde_json::from_str(&t).unwrap())
        .unwrap_or(Value::Null);
    (o.status.code(), report, text(&o))
}

/// trace.csv: its header and rows, as text fields.
fn trace(dir: &Path) -> (Vec<String>, Vec<Vec<String>>) {
    let t = std::fs::read_to_string(dir.join("trace.csv")).unwrap();
    let mut lines = t.lines();
    let header = lines.next().unwrap().split(',').map(String::from).collect();
    let rows = lines
        .map(|l| l.split(',').map(String::from).collect())
        .collect();
    (header, rows)
}

#[test]
fn sim_writes_run_mcap_that_python_mcap_reads_like_the_trace() {
    if !have_python_mcap("sim_writes_run_mcap_that_python_mcap_reads_like_the_trace") {
        return;
    }
    let dir = scratch("mcap-sim");
    let out = dir.join("out");
    sim(&config_path("paper.toml"), &out);
    let (header, rows) = trace(&out);
    assert!(rows.len() > 15_000, "{} rows", rows.len());
    let col = |name: &str| header.iter().position(|h| h == name).unwrap();
    let k = 1500;
    let r = python_check(&out.join("run.mcap"), &[0, k]);
    assert!(
        r["library"].as_str().unwrap().starts_with("mcap-rust/"),
        "{}",
        r["library"]
    );
    assert_eq!(
        r["metadata"]["gecko"]["source"], "gecko sim",
        "{}",
        r["metadata"]
    );
    let channels = r["channels"].as_object().unwrap();
    let mut topics: Vec<&String> = channels.keys().collect();
    topics.sort();
    assert_eq!(topics, ["/command", "/state", "/truth"]);
    for (topic, schema) in [
        ("/state", "gecko.StateSample"),
        ("/command", "gecko.CommandSample"),
        ("/truth", "gecko.TruthSample"),
    ] {
        let c = &channels[topic];
        assert_eq!(c["message_encoding"], "json", "{topic}: {c}");
        assert_eq!(c["schema_encoding"], "jsonschema", "{topic}: {c}");
        assert_eq!(c["schema_name"], schema, "{topic}: {c}");
        let props = c["schema_properties"].as_array().unwrap();
        assert!(props.len() >= 11, "{topic}: {c}");
        assert_eq!(c["schema_properties"], c["schema_required"], "{topic}");
        assert_eq!(
            c["all_fields_present"], true,
            "{topic}: a message lacks a schema field"
        );
        // One message per trace row, also in the summary's statistics.
        assert_eq!(c["count"].as_u64(), Some(rows.len() as u64), "{topic}: {c}");
        assert_eq!(
            c["summary_count"].as_u64(),
            Some(rows.len() as u64),
            "{topic}"
        );
        assert_eq!(c["log_time_increasing"], true, "{topic}");
        // The simulated clock: tick k at k ms.
        assert_eq!(c["first_log_time"].as_u64(), Some(0), "{topic}");
        assert_eq!(
            c["last_log_time"].as_u64(),
            Some((rows.len() as u64 - 1) * 1_000_000),
            "{topic}"
        );
    }
    let st = &r["state"][1];
    assert_eq!(st["index"].as_u64(), Some(k as u64));
    assert_eq!(st["log_time"].as_u64(), Some(k as u64 * 1_000_000));
    let m = &st["message"];
    assert_eq!(m["seq"].as_u64(), Some(k as u64), "{m}");
    assert_eq!(m["sim_time_s"].as_f64(), Some(1.5), "{m}");
    // The same numbers as the trace's row (both written with the shortest round-trip text).
    let row = &rows[k];
    for (field, column) in [
        ("y", "y_m"),
        ("z", "z_m"),
        ("beta", "beta_rad"),
        ("gamma", "gamma_rad"),
    ] {
        let csv: f64 = row[col(column)].parse().unwrap();
        assert_eq!(m[field].as_f64(), Some(csv), "{field} vs {column}: {m}");
    }
    assert_eq!(r["state"][0]["message"]["seq"].as_u64(), Some(0));
}

#[test]
fn replaying_a_sim_recording_gives_its_commands_and_a_changed_gain_does_not() {
    let dir = scratch("replay-sim");
    let paper = config_path("paper.toml");
    let out = dir.join("sim");
    sim(&paper, &out);
    let rows = trace(&out).1.len() as u64;
    let file = out.join("run.mcap");
    let (code, r, said) = replay(&paper, &file, &dir.join("same"));
    assert_eq!(code, Some(0), "{said}");
    assert_eq!(r["ticks"].as_u64(), Some(rows), "{r}");
    assert_eq!(r["compared"].as_u64(), Some(rows), "{r}");
    assert_eq!(r["max_command_diff"].as_f64(), Some(0.0), "{r}");
    assert_eq!(r["differing_ticks"].as_u64(), Some(0), "{r}");
    assert_eq!(r["first_difference"], Value::Null, "{r}");
    assert_eq!(r["identical"], true, "{r}");
    assert_eq!(r["tolerance"].as_f64(), Some(1e-9), "{r}");

    // Twice the tracking gain: the same states make other commands.
    let gain = extending(&dir, "gain.toml", &paper, "[controller]\nkp = [1.0, 1.0]");
    let (code, r, said) = replay(&gain, &file, &dir.join("gain"));
    assert_eq!(code, Some(1), "{said}");
    assert_eq!(r["identical"], false, "{r}");
    assert!(r["max_command_diff"].as_f64().unwrap() > 1e-6, "{r}");
    assert!(r["differing_ticks"].as_u64().unwrap() > 100, "{r}");
    let first = &r["first_difference"];
    assert!(first["tick"].as_u64().unwrap() < rows, "{r}");
    assert_ne!(first["recorded"], first["replayed"], "{r}");
    assert!(said.contains("first difference at tick"), "{said}");
}

#[test]
fn replaying_a_lockstep_run_of_the_processes_gives_its_commands() {
    let dir = scratch("replay-run");
    let paper = config_path("paper.toml");
    let out = dir.join("run");
    let prefix = gecko_testkit::prefix("replay-run");
    let o = gecko(&[
        "run",
        "--lockstep",
        "--config",
        s(&paper),
        "--out",
        s(&out),
        "--prefix",
        &prefix,
        "--no-plots",
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let rec = gecko_record::reader::read_file(&out.join("run.mcap")).unwrap();
    let count = |t: &str| {
        rec.topics
            .iter()
            .find(|(n, _)| n == t)
            .map_or(0, |(_, n)| *n)
    };
    for t in ["/state", "/command", "/truth", "/health"] {
        assert!(count(t) > 0, "{t}: {:?}", rec.topics);
    }
    assert!(rec.states.len() > 19_000, "{}", rec.states.len());
    let (code, r, said) = replay(&paper, &out.join("run.mcap"), &dir.join("replay"));
    assert_eq!(code, Some(0), "{said}");
    assert!(r["compared"].as_u64().unwrap() > 19_000, "{r}");
    assert_eq!(r["max_command_diff"].as_f64(), Some(0.0), "{r}");
    assert_eq!(r["identical"], true, "{r}");
}

/// Waits for `child` at most `limit`; its exit code.
fn wait_within(child: &mut std::process::Child, limit: Duration) -> Option<i32> {
    let t0 = Instant::now();
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            return status.code();
        }
        if t0.elapsed() > limit {
            let _ = child.kill();
            let _ = child.wait();
            panic!("still running after {limit:?}: a hang");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn record_writes_a_live_stack_to_a_valid_file_until_sigterm_or_its_duration() {
    let stack = Stack::start("record", &config_path("paper.toml"), &[]);
    let live = stack.dir.join("live.mcap");
    let mut rec = Command::new(gecko_exe())
        .args(["record", "--prefix", &stack.prefix, "--out", s(&live)])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_secs(3));
    signal(&rec, nix::sys::signal::Signal::SIGTERM);
    assert_eq!(wait_within(&mut rec, Duration::from_secs(10)), Some(0));
    let r = gecko_record::reader::read_file(&live).unwrap();
    let count = |t: &str| r.topics.iter().find(|(n, _)| n == t).map_or(0, |(_, n)| *n);
    // About 3 s of a 1 kHz stack; generous bounds for a loaded machine.
    assert!(r.states.len() > 500, "{:?}", r.topics);
    assert!(r.commands.len() > 500, "{:?}", r.topics);
    assert!(count("/truth") > 500, "{:?}", r.topics);
    assert!(count("/health") > 5, "{:?}", r.topics);
    if have_python_mcap("record_writes_a_live_stack_to_a_valid_file") {
        let p = python_check(&live, &[0]);
        assert_eq!(p["metadata"]["gecko"]["source"], "gecko record");
        for t in ["/state", "/command", "/truth", "/health"] {
            let c = &p["channels"][t];
            assert_eq!(c["count"], c["summary_count"], "{t}: {c}");
            assert_eq!(c["all_fields_present"], true, "{t}");
        }
        assert_eq!(
            p["channels"]["/state"]["count"].as_u64(),
            Some(r.states.len() as u64)
        );
    }

    let short = stack.dir.join("short.mcap");
    let mut cmd = Command::new(gecko_exe());
    cmd.args([
        "record",
        "--prefix",
        &stack.prefix,
        "--out",
        s(&short),
        "--duration-s",
        "1",
    ]);
    let (code, err, took) = gecko_testkit::exits_within(cmd, Duration::from_secs(20));
    assert_eq!(code, Some(0), "{err}");
    assert!(took >= Duration::from_secs(1), "{took:?}");
    let r = gecko_record::reader::read_file(&short).unwrap();
    assert!(r.states.len() > 100, "{:?}", r.topics);
}

#[test]
fn replay_refuses_bad_files_with_a_clear_error() {
    let dir = scratch("replay-bad");
    let paper = config_path("paper.toml");
    let expect = |file: &Path, what: &str| {
        let (code, _, said) = replay(&paper, file, &dir.join("out"));
        assert_eq!(code, Some(2), "{}: {said}", file.display());
        assert!(
            said.contains(what),
            "{}: wanted {what:?} in {said}",
            file.display()
        );
        assert!(!dir.join("out/replay.json").exists());
    };
    let csv = dir.join("trace.csv");
    std::fs::write(&csv, "t_s,y_m\n0.0,1.0\n").unwrap();
    expect(&csv, "not an MCAP file");
    expect(&dir.join("missing.mcap"), "No such file");

    // A short recording, cut short.
    let short = extending(&dir, "short.toml", &paper, "[sim]\nduration_s = 2.0");
    sim(&short, &dir.join("sim"));
    let whole = std::fs::read(dir.join("sim/run.mcap")).unwrap();
    let cut = dir.join("cut.mcap");
    std::fs::write(&cut, &whole[..whole.len() / 2]).unwrap();
    expect(&cut, "cut short");

    // States without commands: nothing to compare with.
    let states_only = dir.join("states-only.mcap");
    let mut w = gecko_record::McapWriter::create(&states_only).unwrap();
    for seq in 0..10u64 {
        let st = gecko_msgs::StateSample {
            seq,
            ..Default::default()
        };
        w.write(gecko_record::topics::STATE, seq, &st).unwrap();
    }
    w.finish().unwrap();
    expect(&states_only, "no messages on /command");

    // A valid MCAP file without a state: a recording of a stack that is not there.
    let empty = dir.join("empty.mcap");
    let prefix = gecko_testkit::prefix("nobody");
    let o = gecko(&[
        "record",
        "--prefix",
        &prefix,
        "--out",
        s(&empty),
        "--duration-s",
        "0.3",
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    assert!(text(&o).contains("nothing was received"), "{}", text(&o));
    expect(&empty, "no messages on /state");
}
