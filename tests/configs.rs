//! Every shipped config loads; bad configs are refused with an error naming the key and file.

use std::path::{Path, PathBuf};

use gecko_config::{ConfigError, Scenario};

/// Every `.toml` under `dir`, subdirectories included, sorted.
fn toml_files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let entries = std::fs::read_dir(dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
    for entry in entries {
        let path = entry.unwrap_or_else(|e| panic!("{e}")).path();
        if path.is_dir() {
            out.extend(toml_files(&path));
        } else if path.extension().is_some_and(|e| e == "toml") {
            out.push(path);
        }
    }
    out.sort();
    out
}

/// Every config under configs/ (deploy/ included) and tests/fixtures/ loads: a new file is
/// covered without a new test.
#[test]
fn every_shipped_config_loads() {
    let fixtures = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures");
    let mut files = toml_files(&gecko_testkit::config_path(""));
    let n_configs = files.len();
    files.extend(toml_files(&fixtures));
    let mut scenarios = 0;
    for path in &files {
        if path.file_name().is_some_and(|f| f == "sweep-ranges.toml") {
            // Not a scenario: the default ranges of `gecko sweep`.
            gecko_sweep::ranges::Ranges::from_file(path).unwrap_or_else(|e| panic!("{e}"));
        } else {
            let s = Scenario::from_file(path).unwrap_or_else(|e| panic!("{e}"));
            assert!(
                s.warnings.is_empty() || s.name == "paper-as-printed",
                "{}: {:?}",
                path.display(),
                s.warnings
            );
            scenarios += 1;
        }
    }
    assert!(
        n_configs >= 10,
        "found only {n_configs} configs under configs/"
    );
    assert!(
        files
            .iter()
            .any(|f| f.components().any(|c| c.as_os_str() == "deploy")),
        "no deploy config found"
    );
    assert!(scenarios >= 9, "found only {scenarios} scenario configs");
}

#[test]
fn paper_as_printed_loads_with_a_hurwitz_warning_and_paper_does_not_warn() {
    let printed = gecko_testkit::load("paper-as-printed.toml");
    assert!(
        printed.warnings.iter().any(|w| w.contains("not Hurwitz")),
        "{:?}",
        printed.warnings
    );
    assert!(gecko_testkit::load("paper.toml").warnings.is_empty());
}

#[test]
fn paper_toml_has_the_papers_numbers() {
    let s = gecko_testkit::load("paper.toml");
    let c = &s.controller;
    assert_eq!(c.model.mass_kg, 0.938);
    assert_eq!(c.model.inertia_kg_m2, [0.00933, 0.00285, 0.01130]);
    assert_eq!(c.gains.kp, [0.5, 0.5]);
    assert_eq!((c.gains.k3, c.gains.k_r, c.gains.k_beta), (10.0, 4.0, 2.0));
    assert_eq!((c.gains.kp_gamma, c.gains.kd_gamma), (5.0, 5.0));
    assert!((c.gains.gamma_d - 15f64.to_radians()).abs() < 1e-15);
    assert_eq!(c.obstacles[0].centre, [-0.2, 1.0]);
    assert_eq!(c.obstacles[0].radius_m, 0.5);
    assert_eq!(c.filter.slip_alphas, [20.0, 10.0]);
    assert_eq!(s.plant.mu_static, 0.5);
    let printed = gecko_testkit::load("paper-as-printed.toml");
    assert_eq!(printed.controller.filter.obstacle_alphas, [0.4, 0.3, 0.3]);
    assert_eq!(printed.controller.startup_press_s, 0.0);
}

/// paper.toml with one line replaced (or appended under its table).
fn variant(find: &str, replace: &str) -> String {
    let text = std::fs::read_to_string(gecko_testkit::config_path("paper.toml"))
        .unwrap_or_else(|e| panic!("{e}"));
    assert!(text.contains(find), "paper.toml has no {find:?}");
    text.replacen(find, replace, 1)
}

#[test]
fn bad_configs_give_errors_that_name_the_key_and_the_file() {
    let cases: &[(&str, &str, &str)] = &[
        ("mass_kg = 0.938", "mass_kg = 0.0", "model.mass_kg"),
        ("mass_kg = 0.938", "mass_kg = -1.0", "model.mass_kg"),
        ("mass_kg = 0.938", "mass_kg = nan", "model.mass_kg"),
        ("mu_static = 0.5", "mu_static = 0.0", "wall.mu_static"),
        ("mu_kinetic = 0.4", "mu_kinetic = 0.6", "wall.mu_kinetic"),
        ("radius_m = 0.5", "radius_m = 0.0", "obstacles[0].radius_m"),
        ("radius_m = 0.5", "radius_m = -0.5", "obstacles[0].radius_m"),
        ("k3 = 10.0", "k3 = 0.0", "controller.k3"),
        ("kp = [0.5, 0.5]", "kp = [0.5, -0.5]", "controller.kp[1]"),
        ("k_beta = 2.0", "k_beta = inf", "controller.k_beta"),
        (
            "gamma_d_deg = 15.0",
            "gamma_d_deg = 95.0",
            "controller.gamma_d_deg",
        ),
        (
            "obstacle_alphas = [8.0, 12.0, 6.0]",
            "obstacle_alphas = [8.0, 0.0, 6.0]",
            "filter.obstacle_alphas[1]",
        ),
        (
            "slip_alphas = [20.0, 10.0]",
            "slip_alphas = [20.0, nan]",
            "filter.slip_alphas[1]",
        ),
        ("mode = \"joint\"", "mode = \"fast\"", "filter.mode"),
        (
            "thrust_max_n = 25.0",
            "thrust_max_n = 0.0",
            "limits.thrust_max_n",
        ),
        ("max_iter = 50", "max_iter = 0", "filter.joint.max_iter"),
        (
            "heading_fraction = 0.8",
            "heading_fraction = 1.2",
            "filter.joint.heading_fraction",
        ),
        (
            "heading_fraction = 0.8",
            "heading_fraction = 0.0",
            "filter.joint.heading_fraction",
        ),
        (
            "braking_reserve_m_s2 = 1.0",
            "braking_reserve_m_s2 = -1.0",
            "filter.joint.braking_reserve_m_s2",
        ),
        ("duration_s = 20.0", "duration_s = -1.0", "sim.duration_s"),
        // The planner's table and the goal's keys.
        (
            "enabled = false",
            "enabled = true\nspeed_m_s = 0.5",
            "planner.speed_m_s",
        ),
        (
            "enabled = false",
            "enabled = true\ncone_fraction = 1.5",
            "planner.cone_fraction",
        ),
        (
            "enabled = false",
            "enabled = true\nresolution_m = 0.0",
            "planner.resolution_m",
        ),
        (
            "enabled = false",
            "enabled = true\nclearance_m = -0.1",
            "planner.clearance_m",
        ),
        ("enabled = false", "enabled = true\nstall = 1.0", "stall"),
        (
            "duration_s = 20.0",
            "duration_s = 20.0\ngoal_time_factor = 0.5",
            "sim.goal_time_factor",
        ),
        (
            "duration_s = 20.0",
            "duration_s = 20.0\ngoal_tolerance_m = 0.0",
            "sim.goal_tolerance_m",
        ),
        // Unknown keys, at the top and in a table: the parser names them.
        (
            "name = \"paper\"",
            "name = \"paper\"\ncolour = \"green\"",
            "colour",
        ),
        ("mass_kg = 0.938", "mass_kg = 0.938\nmass_g = 938", "mass_g"),
        // A missing required key.
        ("mass_kg = 0.938", "", "mass_kg"),
        // A wrong type.
        ("mass_kg = 0.938", "mass_kg = \"heavy\"", "mass_kg"),
    ];
    let file = Path::new("configs/case.toml");
    for (find, replace, key) in cases {
        let err = Scenario::from_toml(&variant(find, replace), file)
            .err()
            .unwrap_or_else(|| panic!("{replace:?} was accepted"));
        let msg = err.to_string();
        assert!(
            msg.contains(key),
            "{replace:?}: {msg:?} does not name {key}"
        );
        assert!(
            msg.contains("configs/case.toml"),
            "{replace:?}: {msg:?} does not name the file"
        );
        if let ConfigError::Invalid { key: k, .. } = &err {
            assert_eq!(k, key);
        }
    }
}

#[test]
fn a_missing_file_is_a_clear_error() {
    let err = Scenario::from_file("configs/does-not-exist.toml")
        .err()
        .unwrap_or_else(|| panic!("loaded"));
    assert!(matches!(err, ConfigError::Read { .. }));
    assert!(err.to_string().contains("does-not-exist.toml"));
}

/// `gecko check-config FILE --explain` prints every key with the value FILE gives it (here a
/// deployment config that extends another), then checks it as before.
#[test]
fn check_config_explain_prints_every_key_with_its_value() {
    let config = gecko_testkit::config_path("deploy/plant.toml");
    let o = std::process::Command::new(gecko_testkit::gecko_exe())
        .arg("check-config")
        .arg(&config)
        .arg("--explain")
        .output()
        .unwrap_or_else(|e| panic!("{e}"));
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{out}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    for s in gecko_config::sections::ALL {
        assert!(out.contains(&s.header()), "{} missing:\n{out}", s.header());
    }
    assert!(
        out.contains("  realtime.sched_fifo_priority = 70\n"),
        "{out}"
    );
    assert!(out.contains("  realtime.mlockall = true  (from "), "{out}");
    assert!(out.contains("controller.toml"), "{out}");
    assert!(out.contains(": ok (scenario \"plant\""), "{out}");
}

/// A config whose keys cannot work together is refused by `gecko check-config`, which names
/// both keys (the example: 100 Hz state, a 5 ms stale-state watchdog).
#[test]
fn check_config_refuses_a_watchdog_shorter_than_two_state_periods() {
    let dir = gecko_testkit::scratch("configs-100hz");
    let base = gecko_testkit::config_path("paper.toml");
    let file = dir.join("100hz.toml");
    let text = format!(
        "extends = {:?}\n[controller]\nrate_hz = 100.0\n[realtime]\nstale_command_ms = 20.0\n",
        base.display().to_string()
    );
    std::fs::write(&file, text).unwrap_or_else(|e| panic!("{e}"));
    let o = std::process::Command::new(gecko_testkit::gecko_exe())
        .arg("check-config")
        .arg(&file)
        .output()
        .unwrap_or_else(|e| panic!("{e}"));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "accepted");
    assert!(
        err.contains("realtime.stale_state_ms") && err.contains("controller.rate_hz"),
        "{err}"
    );
    assert!(err.contains("100hz.toml"), "{err}");
}

/// The controller's deployed config is paper.toml with the deployment's scheduling: the same
/// scenario in every table but its name and `[realtime]` (where the deployment's FIFO
/// priority, CPU and mlockall are, checked against the units in tests/deploy.rs). Installed
/// alone in /etc/gecko it cannot `extends` paper.toml, so this keeps the two equal.
#[test]
fn the_deployed_controller_config_is_paper_toml_with_the_deployments_scheduling() {
    let paper = gecko_testkit::load("paper.toml");
    let mut deployed = gecko_testkit::load("deploy/controller.toml");
    assert_ne!(
        deployed.realtime, paper.realtime,
        "the deployment schedules nothing of its own"
    );
    deployed.name = paper.name.clone();
    deployed.source = paper.source.clone();
    deployed.realtime = paper.realtime;
    assert_eq!(deployed, paper);
}
