//! Plans over the 1000-obstacle facade in a loop (for a profiler).
fn main() {
    let p = gecko_bench::plan::facade(1000);
    let start = gecko_planner::Start {
        position: [0.0, 0.0],
        t: 0.0,
    };
    let mut legs = 0;
    for _ in 0..100 {
        legs += gecko_planner::plan(&p, start, 19.0).legs;
    }
    println!("{legs}");
}
