//! Times one Double-DQN update (batch 32) of each network the project trains, in each
//! precision and thread count, against the same passes with libtorch's own Adam in f32
//! (the CleanRL-shaped step), then the host loops at each vector level the CPU has.
//! `rdattack bench sps` prints the same tables.
//! `cargo run --release --example train_step_bench -p learner`
fn main() {
    common::fpenv::flush_denormals();
    println!("{}", learner::stepbench::subnormal_adam(0.35, 30));
    println!("{}", learner::stepbench::HEADER);
    for row in learner::stepbench::train_step_table(&[2, 1], 30) {
        println!("{row}");
    }
    println!("{}", learner::stepbench::VECTOR_HEADER);
    for row in learner::stepbench::vector_table(30) {
        println!("{row}");
    }
}
