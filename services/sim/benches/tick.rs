//! One controller tick (`Controller::step`: tracking law, safety filter, feedback
//! linearisation) per filter mode, over the states of the paper's scenario.
//!
//! `cargo bench -p gecko-sim --bench tick`. The states are those of a joint-filter run of
//! configs/paper.toml, so about a third of the ticks have an active filter; each iteration
//! steps the controller on the next state of the run, in order.

use criterion::{criterion_group, criterion_main, Criterion};
use gecko_config::Scenario;
use gecko_control::{Controller, FilterMode, WallState};

fn states() -> (Scenario, Vec<WallState>) {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/paper.toml");
    let scenario = Scenario::from_file(path).unwrap_or_else(|e| panic!("{e}"));
    let run = gecko_sim::simulate(&scenario).unwrap_or_else(|e| panic!("{e}"));
    let states = run.trace.iter().map(|r| r.state.measure()).collect();
    (scenario, states)
}

fn tick(c: &mut Criterion) {
    let (scenario, states) = states();
    let dt = scenario.controller.dt_s;
    let mut group = c.benchmark_group("controller_tick");
    for mode in [FilterMode::None, FilterMode::Paper, FilterMode::Joint] {
        let mut params = scenario.controller.clone();
        params.filter.mode = mode;
        let mut controller = Controller::new(params).unwrap_or_else(|e| panic!("{e}"));
        let mut k = 0usize;
        group.bench_function(mode.name(), |b| {
            b.iter(|| {
                let x = &states[k % states.len()];
                let cmd = controller.step((k % states.len()) as f64 * dt, x);
                k += 1;
                std::hint::black_box(cmd)
            })
        });
    }
    group.finish();
}

criterion_group!(benches, tick);
criterion_main!(benches);
