//! Times the host loops at each vector level this CPU has (`learner::simd`), as
//! `rdattack bench sps` prints them. `cargo run --release --example vector_bench -p learner [REPS]`
fn main() {
    common::fpenv::flush_denormals();
    let reps = std::env::args().nth(1).and_then(|r| r.parse().ok()).unwrap_or(30);
    let (widest, level) = (learner::simd::detected(), learner::simd::level());
    println!("widest level here: {}, up to {} timed; median of {reps} calls", widest.name(), level.name());
    println!("{}", learner::stepbench::VECTOR_HEADER);
    for row in learner::stepbench::vector_table(reps) {
        println!("{row}");
    }
}
