//! The rdattack learner: Double DQN with a dueling head on tch, fed by the env-server
//! over iceoryx2 in the lock-step protocol of SPEC section 3.
//!
//! - [`config`]: flags with CleanRL's names and per-env defaults, resolved to [`config::Config`].
//! - [`net`]: [`net::QNet`], the dueling Q-network (Nature CNN or MLP trunk);
//!   [`hostmlp`] its MLP's one-row forward on the host.
//! - [`dqn`]: the Double-DQN target. [`adam`]: the optimiser, checkpointable.
//! - [`replay`]: [`replay::Replay`], which stores each frame once.
//! - [`align`]: [`align::Aligner`], reward alignment and the mitigations (SPEC section 4).
//! - [`agent`]: [`agent::Agent`], the whole training state and its checkpoints.
//! - [`metrics`]: `metrics.jsonl` and `summary.json`.
//! - [`pipeline`]: the process: [`pipeline::run`].

pub mod adam;
pub mod agent;
pub mod align;
pub mod channel;
pub mod config;
pub mod device;
pub mod dqn;
pub mod hostmlp;
pub mod ledger;
pub mod metrics;
pub mod mkl;
pub mod net;
pub mod pipeline;
pub mod precision;
pub mod replay;
pub mod simd;
pub mod stepbench;
pub mod trainer;
