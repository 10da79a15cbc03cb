//! `gecko sweep`: scenario generation, classification, outputs, reruns of one seed, the CLI,
//! and the ranges' and waypoint targets' validation.

use std::path::{Path, PathBuf};
use std::process::Command;

use gecko_control::{FilterMode, Obstacle};
use gecko_sweep::output::{csv_row, CSV_HEADER};
use gecko_sweep::{Class, Ranges};

fn tmp(name: &str) -> gecko_testkit::Scratch {
    gecko_testkit::scratch(&format!("sweep-{name}"))
}

fn gecko(args: &[&str]) -> std::process::Output {
    Command::new(gecko_testkit::gecko_exe())
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap_or_else(|e| panic!("{e}"))
}

fn paper() -> PathBuf {
    gecko_testkit::config_path("paper.toml")
}

#[test]
fn a_small_sweep_in_process_and_through_the_cli_agree_and_reruns_reproduce_rows() {
    let base = gecko_testkit::load("paper.toml");
    let ranges = Ranges::defaults().unwrap();
    let seeds = gecko_sweep::seeds(5, 24);
    let mut done = 0;
    let records = gecko_sweep::run_all(&base, &ranges, &seeds, FilterMode::Joint, 2, &mut |_| {
        done += 1
    })
    .unwrap();
    assert_eq!(done, 24);
    assert_eq!(records.len(), 24);
    for (r, s) in records.iter().zip(&seeds) {
        assert_eq!(r.drawn.seed, *s, "records come back in seed order");
        assert!((1..=4).contains(&r.drawn.obstacles.len()));
        assert!(r.drawn.mu >= 0.35 && r.drawn.mu <= 0.9);
        assert!(r.drawn.mu_kinetic <= r.drawn.mu);
        for o in &r.drawn.obstacles {
            let gap = o.centre[0].hypot(o.centre[1]) - o.radius_m;
            assert!(gap >= 0.1 - 1e-12, "start inside an obstacle: {o:?}");
        }
    }
    // The draws cover the shapes (24 draws of three equally weighted shapes).
    for shape in ["paper", "line", "waypoints"] {
        assert!(
            records.iter().any(|r| r.drawn.shape.name() == shape),
            "no {shape} target"
        );
    }

    let out = tmp("cli");
    let out_s = out.to_str().unwrap();
    let run = gecko(&[
        "sweep",
        "--config",
        paper().to_str().unwrap(),
        "--n",
        "24",
        "--seed",
        "5",
        "--filter",
        "joint",
        "--out",
        out_s,
    ]);
    let stdout = String::from_utf8_lossy(&run.stdout);
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("sweep.json")).unwrap()).unwrap();
    let failures = json["flags"]["safety_failure"]["count"].as_u64().unwrap();
    let expected_code = if failures == 0 { 0 } else { 1 };
    assert_eq!(run.status.code(), Some(expected_code), "{stdout}");
    assert_eq!(json["n"], 24);
    assert_eq!(json["filter"], "joint");
    let classes: u64 = json["classes"]
        .as_object()
        .unwrap()
        .values()
        .map(|c| c["count"].as_u64().unwrap())
        .sum();
    assert_eq!(classes, 24, "the classes partition the scenarios");
    let png = std::fs::read(out.join("failures.png")).unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");

    // The CLI's rows are the library's rows, to the character.
    let csv = std::fs::read_to_string(out.join("scenarios.csv")).unwrap();
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(lines[0], CSV_HEADER);
    assert_eq!(lines.len(), 25);
    for (line, r) in lines[1..].iter().zip(&records) {
        assert_eq!(*line, csv_row(r));
    }
    let safety = records
        .iter()
        .filter(|r| r.outcome.class.is_safety_failure())
        .count() as u64;
    assert_eq!(safety, failures);

    // Rerunning one scenario alone, with the command sweep.json prints for it, gives its row.
    let worst = json["worst"].as_object().unwrap();
    let (seed, rerun) = match worst.values().next() {
        Some(w) => (
            w["seed"].as_u64().unwrap(),
            w["rerun"].as_str().unwrap().to_string(),
        ),
        None => {
            let s = records[7].drawn.seed;
            (
                s,
                format!(
                    "gecko sweep --config {} --filter joint --only {s} --out {out_s}/seed-{s}",
                    paper().display()
                ),
            )
        }
    };
    let args: Vec<&str> = rerun.split_whitespace().skip(1).collect();
    assert!(args.contains(&"--only"), "{rerun}");
    let one = gecko(&args);
    assert!(one.status.code() == Some(0) || one.status.code() == Some(1));
    let dir = out.join(format!("seed-{seed}"));
    let again = std::fs::read_to_string(dir.join("scenarios.csv")).unwrap();
    let row = lines
        .iter()
        .find(|l| l.starts_with(&format!("{seed},")))
        .unwrap();
    assert_eq!(again.lines().nth(1).unwrap(), *row, "rerun of {seed}");
    for f in ["trace.csv", "summary.json", "path.png", "sweep.json"] {
        assert!(dir.join(f).exists(), "{f} missing after --only");
    }
    // And in-process, with one thread instead of two.
    let single = gecko_sweep::run_one(&base, &ranges, seeds[3], FilterMode::Joint).unwrap();
    assert_eq!(csv_row(&single), csv_row(&records[3]));
}

#[test]
fn an_obstacle_over_the_goal_is_unreachable_and_the_joint_filter_keeps_it_safe() {
    let mut s = gecko_testkit::load("paper.toml");
    let goal = gecko_sweep::scenario::goal(&s);
    s.controller.obstacles.push(Obstacle {
        centre: goal,
        radius_m: 0.3,
    });
    let (o, _) = gecko_sweep::evaluate(&s).unwrap();
    assert!(o.unreachable && !o.summary.reachable && !o.reached && !o.stalled);
    assert!(o.unreachable_reason.is_some(), "{o:?}");
    assert_eq!(o.class, Class::Unreachable, "{o:?}");
    assert!(o.summary.min_h_obst >= -1e-6 && o.summary.slip_distance_m == 0.0);
    // The paper's own goal, without the extra obstacle, is reachable and reached.
    let plain = gecko_testkit::load("paper.toml");
    let (o, _) = gecko_sweep::evaluate(&plain).unwrap();
    assert!(o.summary.reachable && o.reached && !o.stalled, "{o:?}");
    assert_eq!(o.class, Class::Safe, "{o:?}");
}

#[test]
fn the_none_filter_on_the_paper_scenario_is_an_obstacle_violation() {
    let s = gecko_sim::with_filter(gecko_testkit::load("paper.toml"), FilterMode::None);
    let (o, _) = gecko_sweep::evaluate(&s).unwrap();
    assert_eq!(o.class, Class::ObstacleViolation, "{o:?}");
    assert!(o.obstacle_violation && o.slide, "it also slides: {o:?}");
}

#[test]
fn classification_priority_and_the_goal() {
    let base = gecko_testkit::run("paper.toml", FilterMode::Joint).summary;
    let mut s = base.clone();
    assert_eq!(gecko_sweep::classify(&s).class, Class::Safe);
    s.goal_reached = false;
    let o = gecko_sweep::classify(&s);
    assert_eq!(o.class, Class::Stalled);
    assert!(o.stalled && !o.reached);
    s.reachable = false;
    assert_eq!(gecko_sweep::classify(&s).class, Class::Unreachable);
    s.qp_slack_ticks = 3;
    assert_eq!(gecko_sweep::classify(&s).class, Class::SlackUsed);
    s.reachable = true;
    s.goal_reached = true;
    s.slip_distance_m = 1e-4;
    let o = gecko_sweep::classify(&s);
    assert_eq!(o.class, Class::Slide);
    assert!(!o.reached, "a run that slid does not count as reached");
    s.min_h_obst = -0.01;
    assert_eq!(gecko_sweep::classify(&s).class, Class::ObstacleViolation);
    s.detached = true;
    assert_eq!(gecko_sweep::classify(&s).class, Class::Detached);
    s.diverged = true;
    s.diverged_at_s = Some(3.0);
    let o = gecko_sweep::classify(&s);
    assert_eq!(o.class, Class::Diverged);
    assert!(o.obstacle_violation && o.slide && o.detached && !o.reached);
}

#[test]
fn scenarios_are_a_function_of_their_seed() {
    let base = gecko_testkit::load("paper.toml");
    let ranges = Ranges::defaults().unwrap();
    let (a, da) = gecko_sweep::generate(&base, &ranges, 42);
    let (b, db) = gecko_sweep::generate(&base, &ranges, 42);
    assert_eq!(a, b);
    assert_eq!(da, db);
    let (c, _) = gecko_sweep::generate(&base, &ranges, 43);
    assert_ne!(a, c);
    // Over many draws every placement and the grip rule at the start hold.
    let mut goal_covered = 0;
    for seed in 0..300u64 {
        let (s, d) = gecko_sweep::generate(&base, &ranges, seed);
        let mu = s.plant.mu_static * (1.0 - s.controller.filter.joint_grip_margin);
        assert!(s.initial.beta.tan().abs() <= mu * s.initial.gamma.tan() + 1e-12);
        assert_eq!(s.controller.filter.mu, s.plant.mu_static);
        goal_covered += usize::from(d.goal_clearance_m < 0.0);
        assert_eq!(d.obstacles, s.controller.obstacles);
    }
    assert!(goal_covered > 0, "no scenario covers its goal");
}

fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap_or_else(|e| panic!("{e}"));
    p
}

#[test]
fn bad_ranges_give_clear_errors_through_the_cli() {
    let dir = tmp("ranges");
    let defaults = gecko_sweep::ranges::DEFAULT_RANGES_TOML;
    let cases = [
        (
            defaults.replacen("mu = [0.35, 0.9]", "mu = [0.9, 0.35]", 1),
            "`wall.mu`",
        ),
        (
            defaults.replacen("[controller]", "[controller]\nk3 = 1.0", 1),
            "unknown field `k3`",
        ),
        (
            defaults.replacen("waypoint_count = [1, 5]", "waypoint_count = [1, 9]", 1),
            "`target.waypoint_count`",
        ),
    ];
    for (i, (text, expect)) in cases.iter().enumerate() {
        assert_ne!(text, defaults, "case {i} changed nothing");
        let f = write(&dir, &format!("r{i}.toml"), text);
        let r = gecko(&[
            "sweep",
            "--config",
            paper().to_str().unwrap(),
            "--ranges",
            f.to_str().unwrap(),
            "--n",
            "1",
            "--out",
            dir.join("o").to_str().unwrap(),
        ]);
        let err = String::from_utf8_lossy(&r.stderr);
        assert_eq!(r.status.code(), Some(2), "{err}");
        assert!(
            err.contains(expect) && err.contains(&format!("r{i}.toml")),
            "{err}"
        );
    }
    // The shipped file is the built-in default.
    let shipped = gecko_testkit::config_path("sweep-ranges.toml");
    assert_eq!(std::fs::read_to_string(shipped).unwrap(), defaults);
}

#[test]
fn waypoint_targets_load_and_their_errors_name_the_key() {
    let paper = std::fs::read_to_string(paper()).unwrap();
    let start = paper.find("[trajectory]").unwrap();
    let end = paper[start..].find("[sim]").unwrap() + start;
    let with = |t: &str| format!("{}{t}\n\n{}", &paper[..start], &paper[end..]);
    let ok = with("[trajectory]\nkind = \"waypoints\"\npoints_m = [[0.0, 0.0], [0.6, 1.0], [0.4, 2.5]]\nspeed_m_s = 0.3");
    let s = gecko_config::Scenario::from_toml(&ok, Path::new("w.toml")).unwrap();
    let end_point = s.controller.trajectory.sample(100.0).p;
    assert!((end_point.x - 0.4).abs() < 1e-12 && (end_point.y - 2.5).abs() < 1e-12);
    let r = gecko_sim::simulate(&s).unwrap();
    assert!(gecko_sim::is_safe(&r.summary), "{:?}", r.summary);
    assert!(r.summary.final_tracking_error_m < 0.05, "{:?}", r.summary);

    let bad = [
        (
            "[trajectory]\nkind = \"waypoints\"\npoints_m = [[0.0, 0.0]]\nspeed_m_s = 0.2",
            "`trajectory.points_m`",
        ),
        (
            "[trajectory]\nkind = \"waypoints\"\npoints_m = [[0.0, 0.0], [1.0, 1.0]]\nspeed_m_s = -0.2",
            "`trajectory.speed_m_s`",
        ),
        (
            "[trajectory]\nkind = \"waypoints\"\npoints_m = [[0.0, 0.0], [1.0, 1.0]]\nspeed_m_s = 0.2\nspeed = 1.0",
            "speed",
        ),
        (
            "[trajectory]\nkind = \"waypoints\"\npoints_m = [[0.0, 0.0], [1.0, nan]]\nspeed_m_s = 0.2",
            "`trajectory.points_m[1][1]`",
        ),
    ];
    for (t, expect) in bad {
        let e = gecko_config::Scenario::from_toml(&with(t), Path::new("w.toml"))
            .err()
            .unwrap_or_else(|| panic!("accepted: {t}"))
            .to_string();
        assert!(e.contains(expect) && e.contains("w.toml"), "{e}");
    }
}

#[test]
fn seeds_that_broke_the_joint_filter_during_its_development_are_safe() {
    // Each broke a barrier in the first 150 scenarios of the seed-1 sweep at some step of the
    // joint filter's rework (filter.rs and lib.rs say which fix each one needed):
    // 388827238194993751 the nominal a unclamped, 4375169801188451983 and 17078355582101366938
    // the pitch held at the grip's edge, 4809600067565071618 the fallback at the nominal a;
    // 9385570717127186241 and 12131264315488062630 (from the seed-2 sweep) the fallback's
    // pitch torque outside the pitch range (5.97e4 rad/s^2 on one tick, pitch to 72 deg).
    let base = gecko_testkit::load("paper.toml");
    let ranges = Ranges::defaults().unwrap();
    for seed in [
        388827238194993751,
        4375169801188451983,
        17078355582101366938,
        4809600067565071618,
        9385570717127186241,
        12131264315488062630,
    ] {
        let r = gecko_sweep::run_one(&base, &ranges, seed, FilterMode::Joint).unwrap();
        let o = &r.outcome;
        assert!(!o.class.is_safety_failure(), "seed {seed}: {o:?}");
    }
}

#[test]
fn the_speed_limit_keeps_the_held_out_sweeps_turns_from_sliding() {
    // The two slides of the held-out seed-3 sweep at filter.joint.max_speed_m_s = 0.5: the drone
    // ran at 0.46-0.48 m/s, turned past its heading bound with the pitch at 60 deg, and
    // m V beta' needed more grip than the wall gave. At the shipped 0.35 both stay on the wall.
    // The slides at 0.5 are with Clarabel alone (the fast path off, as when the limit was
    // chosen), which rejects 163-410 of those ticks (the braking cascade answers them); with
    // the fast path's exact answers the same runs use slack but do not slide (docs/solver.md).
    let shipped = gecko_testkit::load("paper.toml");
    assert!(shipped.controller.filter.max_speed_m_s <= 0.35);
    let mut fast = gecko_testkit::load("paper.toml");
    fast.controller.filter.max_speed_m_s = 0.5;
    let mut clarabel_only = fast.clone();
    clarabel_only.controller.filter.joint_fast_path = false;
    let ranges = Ranges::defaults().unwrap();
    for seed in [14018639855258606446, 15143773506365346502] {
        let r = gecko_sweep::run_one(&shipped, &ranges, seed, FilterMode::Joint).unwrap();
        assert!(
            !r.outcome.class.is_safety_failure(),
            "seed {seed}: {:?}",
            r.outcome
        );
        let r = gecko_sweep::run_one(&clarabel_only, &ranges, seed, FilterMode::Joint).unwrap();
        assert!(
            r.outcome.slide,
            "seed {seed} at 0.5 m/s, Clarabel alone: {:?}",
            r.outcome
        );
        let r = gecko_sweep::run_one(&fast, &ranges, seed, FilterMode::Joint).unwrap();
        assert!(
            !r.outcome.slide && r.outcome.slack_used,
            "seed {seed} at 0.5 m/s, fast path: {:?}",
            r.outcome
        );
    }
}

#[test]
fn a_target_sideways_on_the_wall_is_followed_only_as_far_as_the_heading_range_allows() {
    // A line at 90 deg (towards -y): at that heading the drone can neither stand nor brake at
    // any pitch it may take. The joint filter keeps |beta| within its bound and the wheels grip.
    let mut s = gecko_testkit::load("paper.toml");
    s.controller.obstacles.clear();
    s.controller.trajectory = gecko_control::Trajectory::Line {
        start: [0.0, 0.0],
        velocity: [-0.2, 0.0],
    };
    let bound = gecko_control::filter::max_heading(&s.controller.filter);
    let (o, run) = gecko_sweep::evaluate(&s).unwrap();
    assert!(!o.class.is_safety_failure() && !o.slide, "{o:?}");
    let widest = run
        .trace
        .iter()
        .map(|r| r.state.beta.abs())
        .fold(0.0, f64::max);
    assert!(
        widest <= bound + 0.01 && widest > 0.5 * bound,
        "widest heading {widest} rad against the bound {bound} rad"
    );
    // Without the filter the heading goes where the target is, and the drone slides.
    let none = gecko_sim::with_filter(s, FilterMode::None);
    let (o, run) = gecko_sweep::evaluate(&none).unwrap();
    let widest = run
        .trace
        .iter()
        .map(|r| r.state.beta.abs())
        .fold(0.0, f64::max);
    assert!(widest > bound + 0.1 && o.slide, "{widest} {o:?}");
}
