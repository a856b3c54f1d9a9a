//! Times one Double-DQN update (batch 32) of each network the project trains, in each
//! precision and thread count, against the same passes with libtorch's own Adam in f32
//! (the CleanRL-shaped step). `rdattack bench sps` prints the same table.
//! `cargo run --release --example train_step_bench -p learner`
fn main() {
    common::fpenv::flush_denormals();
    println!("{}", learner::stepbench::subnormal_adam(0.35, 30));
    println!("{}", learner::stepbench::HEADER);
    for row in learner::stepbench::train_step_table(&[2, 1], 30) {
        println!("{row}");
    }
}
