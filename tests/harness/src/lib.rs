//! gecko's test harness, shared by every end-to-end test in tests/:
//!
//! * where things are: the repo, configs, fixtures, and the workspace's binaries, built for
//!   the test run ([`exe`]);
//! * [`Scratch`]: a temporary directory (tempfile) that is kept, and named, when a test fails;
//! * [`spawn`]: a gecko process with its log in a file; [`signal`], [`exits_within`];
//! * [`Stack`]: a controller and a loopback plant on a prefix of their own, stopped on drop;
//! * [`Observer`]: records a stack's truth, state and command topics;
//! * [`require_root`]: a test that needs root says so and is skipped when not run as root.
//!
//! Tests of decisions (watchdogs, failsafe, holds) are unit tests of the nodes with stepped
//! time; what is here is for what only processes show.
#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)]

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use gecko_config::Scenario;
use gecko_control::FilterMode;
use gecko_msgs::{command_flags, CommandSample, StateSample, TruthSample};
use gecko_runtime::{make_node, now_ns, subscriber, topic, Subscriber};

/// The repo's root.
pub fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// A file in the repo's configs/.
pub fn config_path(name: &str) -> PathBuf {
    repo().join("configs").join(name)
}

/// A file in tests/fixtures/.
pub fn fixture(name: &str) -> PathBuf {
    repo().join("tests/fixtures").join(name)
}

/// Loads a shipped config, panicking with the loader's message.
pub fn load(name: &str) -> Scenario {
    Scenario::from_file(config_path(name)).unwrap_or_else(|e| panic!("{e}"))
}

/// paper.toml with a lattice of 0.3 m obstacles 1.5 m apart on both sides of its path
/// (|y| >= 2.5 m, z from -10 to 15 m, 119 more): dozens of them within the culling distance
/// at every tick, so that the culled joint filter moves between its solver sizes as the drone
/// climbs.
pub fn walled_in() -> Scenario {
    let mut s = load("paper.toml");
    s.name = "walled-in".into();
    for i in 0..17 {
        for y in [-2.5, -4.0, -5.5, -7.0, 2.5, 4.0, 5.5] {
            s.controller.obstacles.push(gecko_control::Obstacle {
                centre: [y, -10.0 + 1.5 * f64::from(i)],
                radius_m: 0.3,
            });
        }
    }
    s
}

/// Runs a shipped config in one process with the given filter.
pub fn run(name: &str, mode: FilterMode) -> gecko_sim::SimRun {
    let s = gecko_sim::with_filter(load(name), mode);
    gecko_sim::simulate(&s).unwrap_or_else(|e| panic!("{e}"))
}

/// A workspace binary, built for this test run: the first call in a test process runs
/// [`build_binaries`], so that `cargo test` alone (which builds a package's binaries only for
/// that package's own tests) runs the binaries of the code under test, never stale ones.
pub fn exe(name: &str) -> PathBuf {
    let dir = match build_binaries() {
        Ok(dir) => dir,
        Err(e) => panic!("{e}"),
    };
    let exe = dir.join(name);
    assert!(
        exe.exists(),
        "{} is not a binary of the workspace (built into {})",
        name,
        dir.display()
    );
    exe
}

/// Where a build of the running test's profile puts its binaries, and the cargo arguments
/// that make it: `<target>/<profile>/deps/<test>` gives `<target>/<profile>`, with
/// `--release` for `release`, nothing for `debug` and `--profile NAME` for a custom profile.
fn build_layout(test_exe: &Path) -> Result<(PathBuf, PathBuf, Vec<String>), String> {
    let mut dir = test_exe.to_path_buf();
    dir.pop();
    if dir.ends_with("deps") {
        dir.pop();
    }
    let profile = dir
        .file_name()
        .and_then(|p| p.to_str())
        .ok_or_else(|| format!("{}: no profile directory above it", test_exe.display()))?
        .to_string();
    let target = dir
        .parent()
        .ok_or_else(|| format!("{}: no target directory above it", dir.display()))?
        .to_path_buf();
    let args = match profile.as_str() {
        "release" => vec!["--release".to_string()],
        "debug" => vec![],
        other => vec!["--profile".to_string(), other.to_string()],
    };
    Ok((dir, target, args))
}

/// Builds the workspace's binaries (`cargo build --workspace --bins`, the build a deployment
/// makes) with the profile and target directory of the running test, once per test process;
/// returns the directory they are in. Its features are resolved without dev-dependencies, so
/// the first time it compiles the libraries again beside `cargo test`'s (about a minute and a
/// half here); after that it rebuilds what changed. (`--tests` would share `cargo test
/// --workspace`'s build, but under `cargo test -p ...` it would build every test of the
/// workspace.) Cargo's own lock orders test processes that build at once; an up-to-date build
/// takes under a second. Its output is shown if it fails.
pub fn build_binaries() -> Result<PathBuf, String> {
    static BUILT: std::sync::OnceLock<Result<PathBuf, String>> = std::sync::OnceLock::new();
    BUILT
        .get_or_init(|| {
            let test_exe = std::env::current_exe().map_err(|e| format!("current_exe: {e}"))?;
            let (dir, target, args) = build_layout(&test_exe)?;
            // `cargo test` gives its path as CARGO; a test binary run by hand falls back to PATH.
            let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
            let mut cmd = Command::new(&cargo);
            cmd.args(["build", "--workspace", "--bins", "--manifest-path"])
                .arg(repo().join("Cargo.toml"))
                .arg("--target-dir")
                .arg(&target)
                .args(&args)
                .env("CARGO_TERM_COLOR", "never");
            let out = cmd
                .output()
                .map_err(|e| format!("{cmd:?} cannot be run: {e}"))?;
            if !out.status.success() {
                return Err(format!(
                    "{cmd:?} failed ({}):\n{}",
                    out.status,
                    String::from_utf8_lossy(&out.stderr)
                ));
            }
            Ok(dir)
        })
        .clone()
}

/// The `gecko` tool.
pub fn gecko_exe() -> PathBuf {
    exe("gecko")
}

/// A temporary directory for one test. Dropping it removes it, unless the test is failing:
/// then it stays, for the logs in it, and its path is printed. Declare it before the
/// processes that write into it, so that they are stopped (dropped) first.
pub struct Scratch(Option<tempfile::TempDir>, PathBuf);

impl std::ops::Deref for Scratch {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.1
    }
}

impl AsRef<Path> for Scratch {
    fn as_ref(&self) -> &Path {
        &self.1
    }
}

impl AsRef<std::ffi::OsStr> for Scratch {
    fn as_ref(&self) -> &std::ffi::OsStr {
        self.1.as_os_str()
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        if std::thread::panicking() {
            if let Some(d) = self.0.take() {
                eprintln!("kept {} for inspection", d.keep().display());
            }
        }
    }
}

/// See [`Scratch`]: `<tmp>/gecko-test-<name>-XXXX`.
pub fn scratch(name: &str) -> Scratch {
    let d = tempfile::Builder::new()
        .prefix(&format!("gecko-test-{name}-"))
        .tempdir()
        .unwrap_or_else(|e| panic!("{e}"));
    let path = d.path().to_path_buf();
    Scratch(Some(d), path)
}

/// A service-name prefix of this test process: two tests never meet.
pub fn prefix(name: &str) -> String {
    format!("gecko-test-{}-{name}", std::process::id())
}

/// Starts `gecko <role> --prefix PREFIX --config CONFIG EXTRA...`; its log goes to
/// `<config's directory>/<role>.log` (appended).
pub fn spawn(role: &str, config: &Path, prefix: &str, extra: &[&str]) -> Child {
    let log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(config.with_file_name(format!("{role}.log")))
        .unwrap_or_else(|e| panic!("{e}"));
    Command::new(gecko_exe())
        .args([role, "--prefix", prefix, "--config"])
        .arg(config)
        .args(extra)
        .env("RUST_LOG", "info")
        .env("NO_COLOR", "1")
        .stdout(Stdio::null())
        .stderr(log)
        .spawn()
        .unwrap_or_else(|e| panic!("{e}"))
}

/// Sends `sig` to `child`; returns when \[ns\].
pub fn signal(child: &Child, sig: nix::sys::signal::Signal) -> u64 {
    let t = now_ns();
    nix::sys::signal::kill(nix::unistd::Pid::from_raw(child.id() as i32), sig)
        .unwrap_or_else(|e| panic!("{e}"));
    t
}

/// Stops `child`: SIGCONT (a stopped process would not see SIGTERM), SIGTERM, then SIGKILL.
pub fn stop(child: &mut Child) {
    if let Ok(None) = child.try_wait() {
        let _ = nix::sys::signal::kill(
            nix::unistd::Pid::from_raw(child.id() as i32),
            nix::sys::signal::Signal::SIGCONT,
        );
    }
    gecko_runtime::process::terminate(child, Duration::from_secs(5));
}

/// Runs `cmd` and waits at most `limit`; returns (exit code, stderr, elapsed).
pub fn exits_within(mut cmd: Command, limit: Duration) -> (Option<i32>, String, Duration) {
    let started = Instant::now();
    let mut child = cmd
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("{cmd:?}: {e}"));
    loop {
        if let Some(status) = child.try_wait().unwrap_or(None) {
            let mut err = String::new();
            if let Some(mut e) = child.stderr.take() {
                let _ = std::io::Read::read_to_string(&mut e, &mut err);
            }
            return (status.code(), err, started.elapsed());
        }
        if started.elapsed() > limit {
            let _ = child.kill();
            let _ = child.wait();
            panic!("{cmd:?} still running after {limit:?}: a hang");
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Whether a missing test peer (systemd-analyze, python3 or a Python package) fails the test
/// instead of skipping it: under tests/run, which installs the peers and sets
/// `GECKO_TEST_PEERS=required`, and under CI (`CI` set, not empty, "0" or "false").
pub fn peers_required() -> bool {
    let set =
        |name: &str| std::env::var(name).is_ok_and(|v| !v.is_empty() && v != "0" && v != "false");
    std::env::var("GECKO_TEST_PEERS").is_ok_and(|v| v == "required") || set("CI")
}

/// Whether python3 runs `probe` (Python code that imports what a test needs, from pip
/// package `package`); without it the test is skipped with the reason printed, except where
/// [`peers_required`], where it fails.
pub fn have_python(test: &str, probe: &str, package: &str) -> bool {
    let reason = match Command::new("python3").args(["-c", probe]).output() {
        Err(e) => format!("python3 cannot be run: {e}"),
        Ok(o) if !o.status.success() => format!(
            "{package} cannot be imported: {}",
            String::from_utf8_lossy(&o.stderr)
                .lines()
                .last()
                .unwrap_or("")
        ),
        Ok(_) => return true,
    };
    assert!(
        !peers_required(),
        "{test}: the test peers are required and {reason}; tests/install-peers installs it"
    );
    eprintln!(
        "SKIPPED {test}: {reason} (tests/install-peers installs it; under tests/run this fails)"
    );
    false
}

/// Whether this process runs as root.
pub fn is_root() -> bool {
    nix::unistd::geteuid().is_root()
}

/// For a test that needs root: true when it may run; otherwise prints why it is skipped.
pub fn require_root(test: &str, why: &str) -> bool {
    if is_root() {
        return true;
    }
    eprintln!("skipped {test}: it needs root ({why})");
    false
}

/// A free UDP port on 127.0.0.1 (free when asked; good enough for a test).
pub fn free_udp_port() -> u16 {
    std::net::UdpSocket::bind("127.0.0.1:0")
        .and_then(|s| s.local_addr())
        .map(|a| a.port())
        .unwrap_or_else(|e| panic!("{e}"))
}

/// The q-quantile of `v` (sorted in place).
pub fn quantile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(((v.len() as f64 - 1.0) * q).round() as usize)
        .copied()
        .unwrap_or(f64::NAN)
}

/// ns as ms.
pub fn ms(ns: u64) -> f64 {
    ns as f64 / 1e6
}

/// Everything of one stack, recorded by a test node.
pub struct Observer {
    /// Kept alive for the subscribers.
    _node: gecko_runtime::IpcNode,
    truth_sub: Subscriber<topic::Truth>,
    state_sub: Subscriber<topic::State>,
    command_sub: Subscriber<topic::Command>,
    /// Truth samples in arrival order.
    pub truths: Vec<TruthSample>,
    /// States in arrival order, with their arrival time.
    pub states: Vec<(StateSample, u64)>,
    /// Commands in arrival order.
    pub commands: Vec<CommandSample>,
}

impl Observer {
    /// Subscribes to `prefix`'s truth, state and command with recorder buffers.
    pub fn new(prefix: &str) -> Self {
        let node = make_node("gecko-test-observer").unwrap_or_else(|e| panic!("{e}"));
        let big = gecko_runtime::MAX_BUFFER;
        Observer {
            truth_sub: subscriber::<topic::Truth>(&node, prefix, big)
                .unwrap_or_else(|e| panic!("{e}")),
            state_sub: subscriber::<topic::State>(&node, prefix, big)
                .unwrap_or_else(|e| panic!("{e}")),
            command_sub: subscriber::<topic::Command>(&node, prefix, big)
                .unwrap_or_else(|e| panic!("{e}")),
            _node: node,
            truths: Vec::new(),
            states: Vec::new(),
            commands: Vec::new(),
        }
    }

    /// Takes what arrived.
    pub fn drain(&mut self) {
        while let Ok(Some(t)) = self.truth_sub.receive() {
            self.truths.push(t.payload);
        }
        while let Ok(Some(s)) = self.state_sub.receive() {
            self.states.push((s.payload, s.received_ns));
        }
        while let Ok(Some(c)) = self.command_sub.receive() {
            self.commands.push(c.payload);
        }
    }

    /// Records until `done` holds (then true) or `timeout` passes (false).
    pub fn until(&mut self, timeout: Duration, mut done: impl FnMut(&Observer) -> bool) -> bool {
        let until = Instant::now() + timeout;
        while Instant::now() < until {
            self.drain();
            if done(self) {
                return true;
            }
            std::thread::sleep(Duration::from_micros(200));
        }
        false
    }

    /// The first command published after `t` \[ns\] with (or without) the failsafe flag.
    pub fn command_after(&self, t: u64, failsafe: bool) -> Option<CommandSample> {
        self.commands
            .iter()
            .find(|c| c.publish_ns > t && (c.flags & command_flags::FAILSAFE != 0) == failsafe)
            .copied()
    }

    /// The stamp of the state published right after plant step `seq` (the step that chose
    /// whether to hold): an upper bound on when the plant decided.
    pub fn decided_at(&self, seq: u64) -> Option<u64> {
        self.states
            .iter()
            .find(|(s, _)| s.seq == seq + 1)
            .map(|(s, _)| s.stamp_ns)
    }

    /// The first plant step after `t` \[ns\] that held (or followed), and when it was decided.
    pub fn step_after(&self, t: u64, holding: bool) -> Option<(TruthSample, u64)> {
        self.truths
            .iter()
            .filter(|tr| (tr.holding != 0) == holding)
            .filter_map(|tr| Some((*tr, self.decided_at(tr.seq)?)))
            .find(|(_, at)| *at > t)
    }

    /// The controller's first failsafe command after `t` \[ns\] (waits up to 2 s for it).
    pub fn failsafe_after(&mut self, t: u64, what: &str) -> CommandSample {
        self.until(Duration::from_secs(2), |o| {
            o.command_after(t, true).is_some()
        });
        self.command_after(t, true)
            .unwrap_or_else(|| panic!("{what}: no failsafe command"))
    }

    /// Waits until the plant follows the controller's law (not its failsafe) for a while.
    pub fn wait_following(&mut self, what: &str) {
        let ok = self.until(Duration::from_secs(15), |o| {
            o.commands.len() > 1500
                && o.commands
                    .iter()
                    .rev()
                    .take(200)
                    .all(|c| c.flags & command_flags::FAILSAFE == 0)
                && o.truths.iter().rev().take(200).all(|t| t.holding == 0)
        });
        assert!(ok, "{what}: the plant never followed the controller");
    }
}

/// A controller and a plant on their own prefix, with an observer; both processes are
/// stopped when it drops, also on a failed assertion.
pub struct Stack {
    /// Where the config and the logs are.
    pub dir: Scratch,
    /// The config both run.
    pub config: PathBuf,
    /// Their service-name prefix.
    pub prefix: String,
    /// The recorder.
    pub o: Observer,
    /// The controller process.
    pub controller: Child,
    /// The plant process.
    pub plant: Child,
}

impl Stack {
    /// Starts the stack of `config` (copied into the scratch directory, so that the logs sit
    /// beside it), the plant with `plant_args`.
    pub fn start(name: &str, config: &Path, plant_args: &[&str]) -> Stack {
        let dir = scratch(name);
        let local = dir.join("stack.toml");
        let text = std::fs::read_to_string(config).unwrap_or_else(|e| panic!("{e}"));
        std::fs::write(&local, rebase_extends(&text, config)).unwrap_or_else(|e| panic!("{e}"));
        let prefix = prefix(name);
        let o = Observer::new(&prefix);
        let controller = spawn("controller", &local, &prefix, &[]);
        let plant = spawn("plant", &local, &prefix, plant_args);
        Stack {
            dir,
            config: local,
            prefix,
            o,
            controller,
            plant,
        }
    }

    /// The last lines of a process's log, for a failure message.
    pub fn log_tail(&self, role: &str) -> String {
        let text =
            std::fs::read_to_string(self.dir.join(format!("{role}.log"))).unwrap_or_default();
        let lines: Vec<&str> = text.lines().collect();
        lines[lines.len().saturating_sub(15)..].join("\n")
    }

    /// Stops both processes and removes the directory (what dropping it does).
    pub fn stop(self) {}
}

impl Drop for Stack {
    fn drop(&mut self) {
        stop(&mut self.plant);
        stop(&mut self.controller);
        // Then the fields drop: the scratch directory goes unless the test failed.
    }
}

/// A config's text with a relative `extends = "..."` made absolute against `original`'s
/// directory, so that the copy loads from anywhere.
pub fn rebase_extends(text: &str, original: &Path) -> String {
    let dir = original.parent().unwrap_or(Path::new("."));
    text.lines()
        .map(|l| {
            let t = l.trim_start();
            match t.strip_prefix("extends").map(str::trim_start) {
                Some(rest) if rest.starts_with('=') => {
                    let v = rest[1..].trim().trim_matches('"');
                    if Path::new(v).is_absolute() {
                        l.to_string()
                    } else {
                        format!("extends = {:?}", dir.join(v).display().to_string())
                    }
                }
                _ => l.to_string(),
            }
        })
        .collect::<Vec<_>>()
        .join("\n")
        + "\n"
}

/// Writes `dir/name`: a config that extends `base` and sets `overrides` (TOML tables). What
/// a test changes on top of a shipped config, without editing the shipped text.
pub fn extending(dir: &Path, name: &str, base: &Path, overrides: &str) -> PathBuf {
    let base = std::fs::canonicalize(base).unwrap_or_else(|e| panic!("{}: {e}", base.display()));
    let path = dir.join(name);
    let text = format!(
        "extends = {:?}\n\n{overrides}\n",
        base.display().to_string()
    );
    std::fs::write(&path, text).unwrap_or_else(|e| panic!("{e}"));
    path
}

/// A shipped HIL config (`configs/base`) with its `[mavlink]` links (bridge, autopilot), its
/// duration and `extra` (TOML lines of `[mavlink]`) set: a config in `dir` that extends it.
/// Unless `extra` says how it signs, it signs with `dir/hil.key` (made by `gecko hil` on
/// first use), so that each test has its own key and signing state files.
pub fn hil_config(
    dir: &Path,
    base: &str,
    links: (&str, &str),
    duration_s: f64,
    extra: &str,
) -> PathBuf {
    let signing = if extra.contains("signing_key_file") || extra.contains("insecure_unsigned") {
        String::new()
    } else {
        format!(
            "signing_key_file = {:?}\n",
            dir.join("hil.key").display().to_string()
        )
    };
    extending(
        dir,
        base,
        &config_path(base),
        &format!(
            "[sim]\nduration_s = {duration_s:.1}\n\n[mavlink]\nbridge_link = {:?}\nautopilot_link = {:?}\n{signing}{extra}",
            links.0, links.1
        ),
    )
}

/// [`hil_config`] over UDP, both ends on one free port of 127.0.0.1 (the bridge binds it,
/// the sim-autopilot sends to it): (config, port).
pub fn hil_udp_config(dir: &Path, base: &str, duration_s: f64, extra: &str) -> (PathBuf, u16) {
    let port = free_udp_port();
    let links = (
        format!("udpin:127.0.0.1:{port}"),
        format!("udpout:127.0.0.1:{port}"),
    );
    let config = hil_config(dir, base, (&links.0, &links.1), duration_s, extra);
    (config, port)
}

/// A child process that is killed when the guard drops, also when a test's assertion fails
/// before it could stop it (a hung process must not outlive its test).
pub struct KillOnDrop(pub Child);

impl std::ops::Deref for KillOnDrop {
    type Target = Child;
    fn deref(&self) -> &Child {
        &self.0
    }
}

impl std::ops::DerefMut for KillOnDrop {
    fn deref_mut(&mut self) -> &mut Child {
        &mut self.0
    }
}

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_test_binary_names_its_profile_and_target_directory() {
        let (dir, target, args) =
            build_layout(Path::new("/t/target/release/deps/hil-0123")).unwrap();
        assert_eq!(dir, Path::new("/t/target/release"));
        assert_eq!(target, Path::new("/t/target"));
        assert_eq!(args, ["--release"]);
        let (dir, _, args) = build_layout(Path::new("/t/target/debug/deps/hil-0123")).unwrap();
        assert_eq!(dir, Path::new("/t/target/debug"));
        assert!(args.is_empty());
        let (_, _, args) = build_layout(Path::new("/t/target/small/deps/x")).unwrap();
        assert_eq!(args, ["--profile", "small"]);
        assert!(build_layout(Path::new("/x")).is_err());
    }

    #[test]
    fn the_workspace_binaries_are_built_for_the_test_run() {
        for name in ["gecko", "gecko-controller", "gecko-plant", "gecko-bridge"] {
            assert!(exe(name).is_file(), "{name}");
        }
    }
}
