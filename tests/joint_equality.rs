//! Every joint tick's answer equals Clarabel's: at least 100,000 joint QPs from simulated runs
//! (the paper's scenario, then sweep scenarios until the count is reached), each answered in
//! its run as the controller answers it (the active-set fast path, or Clarabel when the fast
//! path gives up) and solved again by Clarabel alone at tolerances of 1e-14
//! ([`JointQp::reference_settings`]; at the hot path's 1e-8 Clarabel's own answer is off by
//! more than 1e-6 on a few percent of these ticks); the inputs and the slack must agree to
//! 1e-6. Where they do not, the tick's answer must satisfy every hard row (to 1e-12) and cost less than
//! Clarabel's (Clarabel stopped short of the optimum), on at most 1 problem in 10,000. Ticks
//! whose nominal input is feasible solve nothing and are not counted.

use gecko_config::Scenario;
use gecko_control::qp::{JointOutcome, JointQp, SolvePath};
use gecko_control::FilterMode;
use gecko_planner::pilot::PlanWait;
use gecko_planner::Pilot;
use gecko_plant::Plant;

/// Inputs and slack must agree to this.
const TOL: f64 = 1e-6;
/// Joint QPs to compare.
const PROBLEMS: u64 = 100_000;

#[derive(Debug, Default)]
struct Tally {
    problems: u64,
    fast_path: u64,
    clarabel: u64,
    /// Ticks that Clarabel alone rejects (its answer fails our check).
    clarabel_rejects: u64,
    /// Ticks whose answers differ by more than [`TOL`].
    beyond: u64,
    /// Ticks that differ by more than [`TOL`] where the tick's answer satisfies every hard row
    /// and costs less than Clarabel's: Clarabel stopped short of the optimum.
    clarabel_worse: u64,
    worst_input: f64,
    worst_slack: f64,
    worst_at: String,
}

fn inputs_and_slack(o: &JointOutcome) -> Option<([f64; 3], f64)> {
    match o {
        JointOutcome::Solved { inputs, slack } => Some(([inputs.0, inputs.1, inputs.2], slack.0)),
        JointOutcome::Rejected(_) => None,
    }
}

/// The QP's cost at `u` (each slack at what its row needs) and the worst excess of a hard row.
fn cost(
    p: &gecko_control::qp::JointProblem<'_>,
    w: &gecko_control::JointWeights,
    u: [f64; 3],
) -> (f64, f64) {
    let (t0, g0, a0) = p.nominal;
    let mut f = w.tau_beta * (u[0] - t0).powi(2)
        + w.tau_gamma * (u[1] - g0).powi(2)
        + w.accel * (u[2] - a0).powi(2);
    for c in p.soft {
        let s = (-c.eval(u[0], u[1], u[2])).max(0.0) / gecko_control::qp::soft_row_scale(c);
        f += w.slack_quadratic * s * s + w.slack_linear * s;
    }
    let mut worst = (u[2] - p.accel_bounds.1).max(p.accel_bounds.0 - u[2]);
    worst = worst.max((u[1] - p.tau_gamma_bounds.1).max(p.tau_gamma_bounds.0 - u[1]));
    let [t, tb, tg] = p.torque_affine;
    for k in 0..3 {
        let tau = t[k] + tb[k] * u[0] + tg[k] * u[1];
        worst = worst.max(tau.abs() - p.torque_max[k]);
    }
    (f, worst)
}

/// Runs `s` closed loop (pilot and plant, as `gecko sim` does) and compares every solving
/// tick's answer with Clarabel's on the same problem.
fn compare(name: &str, s: &Scenario, tally: &mut Tally) {
    let p = &s.controller;
    let mut pilot = Pilot::new(p.clone(), s.goal_time_s(), PlanWait::Deterministic)
        .unwrap_or_else(|e| panic!("{name}: {e}"));
    let mut plant = Plant::new(s.plant, s.initial);
    let mut clarabel: Option<JointQp> = None;
    let ticks = (s.duration_s / p.dt_s).round() as u64;
    for k in 0..ticks {
        let x = plant.state().measure();
        let cmd = pilot.step(k as f64 * p.dt_s, &x);
        let filter = pilot.controller().filter();
        let (Some((problem, outcome)), Some(qp)) = (filter.last_joint(), filter.joint_qp()) else {
            panic!("{name}: not a joint run");
        };
        let path = qp.last_path();
        if matches!(path, SolvePath::FastPath(_) | SolvePath::Clarabel(_)) {
            let reference = clarabel.get_or_insert_with(|| {
                let settings = JointQp::reference_settings().unwrap_or_else(|e| panic!("{e}"));
                let mut qp =
                    JointQp::with_settings(problem.soft.len(), p.filter.joint_weights, settings)
                        .unwrap_or_else(|e| panic!("{e}"));
                qp.set_fast_path(false);
                qp
            });
            let want = reference.solve(&problem);
            tally.problems += 1;
            match path {
                SolvePath::FastPath(_) => tally.fast_path += 1,
                _ => {
                    tally.clarabel += 1;
                }
            }
            match (inputs_and_slack(&outcome), inputs_and_slack(&want)) {
                (Some((u, s1)), Some((v, s2))) => {
                    let d = (0..3).map(|j| (u[j] - v[j]).abs()).fold(0.0, f64::max);
                    let ds = (s1 - s2).abs();
                    if d > tally.worst_input {
                        tally.worst_input = d;
                        tally.worst_at = format!("{name} tick {k} ({path:?})");
                    }
                    tally.worst_slack = tally.worst_slack.max(ds);
                    let (cost_tick, worst_tick) = cost(&problem, &p.filter.joint_weights, u);
                    let (cost_ref, _) = cost(&problem, &p.filter.joint_weights, v);
                    if (d > TOL || ds > TOL) && worst_tick <= 1e-12 && cost_tick < cost_ref {
                        // Clarabel's answer is the less accurate one: the tick's satisfies
                        // every hard row and costs less.
                        tally.clarabel_worse += 1;
                        if tally.clarabel_worse <= 5 {
                            eprintln!(
                            "{name} tick {k} ({path:?}): {d:.2e} from Clarabel's answer, whose \
                             cost is {:.2e} higher (inputs {u:?} vs {v:?})",
                            cost_ref - cost_tick
                        );
                        }
                    } else if d > TOL || ds > TOL {
                        tally.beyond += 1;
                        if tally.beyond <= 5 {
                            eprintln!(
                                "{name} tick {k} ({path:?}): inputs {u:?} vs Clarabel's {v:?}, \
                                 slack {s1} vs {s2}; cost, worst hard row: {:?} vs {:?}; clarabel iters {}",
                                cost(&problem, &p.filter.joint_weights, u),
                                cost(&problem, &p.filter.joint_weights, v),
                                reference.last_iterations(),
                            );
                        }
                    }
                }
                (None, None) => {}
                (got, None) => {
                    tally.clarabel_rejects += 1;
                    eprintln!("{name} tick {k}: Clarabel alone rejects; the tick answered {got:?}");
                }
                (None, Some(_)) => {
                    panic!("{name} tick {k}: the tick was rejected, Clarabel alone solves it")
                }
            }
        }
        let truth = plant.step(cmd.thrust_n, cmd.torque_nm);
        if truth.detached || truth.non_finite {
            break;
        }
    }
}

#[test]
fn every_joint_tick_equals_clarabels_answer_on_100k_recorded_problems() {
    let started = std::time::Instant::now();
    let base = gecko_testkit::load("paper.toml");
    assert_eq!(base.controller.filter.mode, FilterMode::Joint);
    assert!(
        base.controller.filter.joint_fast_path,
        "the shipped config runs the fast path"
    );
    let mut tally = Tally::default();
    compare("paper.toml", &base, &mut tally);
    let paper = tally.problems;
    let ranges = gecko_sweep::Ranges::defaults().unwrap_or_else(|e| panic!("{e}"));
    let mut scenarios = 0;
    for seed in gecko_sweep::seeds(16, 400) {
        if tally.problems >= PROBLEMS {
            break;
        }
        let (s, _) = gecko_sweep::scenario_for(&base, &ranges, seed, FilterMode::Joint);
        compare(&format!("sweep seed {seed}"), &s, &mut tally);
        scenarios += 1;
    }
    eprintln!(
        "{} joint QPs ({paper} from paper.toml, the rest from {scenarios} sweep scenarios): \
         fast path {}, Clarabel {} (fast path gave up), Clarabel alone rejected {}; {} beyond \
         {TOL:e}, {} more where Clarabel's answer costs more; worst difference: inputs {:.2e} ({}), slack {:.2e}; {:.1} s",
        tally.problems,
        tally.fast_path,
        tally.clarabel,
        tally.clarabel_rejects,
        tally.beyond,
        tally.clarabel_worse,
        tally.worst_input,
        tally.worst_at,
        tally.worst_slack,
        started.elapsed().as_secs_f64(),
    );
    assert!(
        tally.problems >= PROBLEMS,
        "only {} problems",
        tally.problems
    );
    assert_eq!(
        tally.beyond, 0,
        "answers that differ from Clarabel's by more than {TOL:e}"
    );
    assert_eq!(
        tally.clarabel_rejects, 0,
        "problems the reference Clarabel does not solve"
    );
    assert!(
        tally.clarabel_worse * 10_000 <= tally.problems,
        "{} answers beyond {TOL:e} of Clarabel's (cheaper than its)",
        tally.clarabel_worse
    );
    // The comparison is of the fast path: it must be what answers.
    assert!(
        tally.fast_path * 100 >= tally.problems * 99,
        "fast path answered {} of {}",
        tally.fast_path,
        tally.problems
    );
}

/// With the fast path off (every solving tick to Clarabel at the hot path's 1e-8 tolerances,
/// as before the fast path), the same comparison on the paper's scenario: Clarabel's own
/// answers are off the reference by more than 1e-6 on many ticks. This is the size of the
/// change the fast path makes to a run's commands.
#[test]
fn with_the_fast_path_off_the_hot_clarabels_answers_are_within_its_tolerance_of_the_optimum() {
    let mut s = gecko_testkit::load("paper.toml");
    s.controller.filter.joint_fast_path = false;
    let mut tally = Tally::default();
    compare("paper.toml, fast path off", &s, &mut tally);
    eprintln!(
        "paper.toml, fast path off: {} joint QPs, all Clarabel; {} beyond {TOL:e} of the \
         reference, worst {:.2e} ({})",
        tally.problems,
        tally.beyond + tally.clarabel_worse,
        tally.worst_input,
        tally.worst_at
    );
    assert_eq!(tally.fast_path, 0);
    assert!(tally.problems > 5000, "{} problems", tally.problems);
    // The hot path's Clarabel is not the reference: its gap tolerance is 1e-8 of a cost of
    // about 3e4, and on the flat direction of the cost (w_g = 0.1) that leaves tau_gamma~ up
    // to 7.3e-3 off (measured); the fast path's answers are the reference's to 1e-6.
    assert!(
        tally.worst_input > TOL && tally.worst_input < 1e-2,
        "{}",
        tally.worst_input
    );
}
