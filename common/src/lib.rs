//! Everything that crosses a process boundary in rdattack.
//!
//! - [`wire`]: the fixed-size `#[repr(C)]` messages of the lock-step protocol
//!   (SPEC section 3): [`wire::EnvInfo`], [`wire::ObsHeader`], [`wire::RawReward`],
//!   [`wire::Delivery`], [`wire::Actions`], [`wire::EpisodeStats`], [`wire::QHeader`].
//! - [`names`]: every iceoryx2 service name, under a per-run prefix. No other crate spells one.
//! - [`channels`]: the service builders with their quality-of-service settings, so both ends
//!   of a channel open it with the same settings.
//! - [`config`]: the modes shared by several processes ([`config::EnvKind`],
//!   [`config::Mitigation`], [`config::MissingReward`]).
//! - [`tag`]: the reward integrity tag (HMAC-SHA256, SPEC section 4).
//! - [`clock`]: the monotonic host clock every message is stamped with.
//! - [`records`]: the typed files of a run folder (summary, metric rows, attacker report,
//!   experiment marker) that writers and readers share.
//! - [`telemetry`]: the one-way latency of every hop, in HDR histograms, and the files
//!   the processes keep of them in a run folder.
//! - [`wait`]: the one wait loop of every pipeline process, with its timings.
//! - [`proc`]: signals between the project's processes (the one kill(2) binding).
//! - [`fpenv`]: the floating-point environment of the processes that train (subnormals
//!   flushed to zero).

pub mod channels;
pub mod clock;
pub mod config;
pub mod fpenv;
pub mod logging;
pub mod names;
pub mod proc;
pub mod records;
pub mod tag;
pub mod telemetry;
pub mod wait;
pub mod wire;

/// Errors at the boundary between a process and the shared-memory transport.
#[derive(Debug, thiserror::Error)]
pub enum ChannelError {
    /// A service could not be created or opened; the string names the service and the cause.
    #[error("iceoryx2 service `{service}`: {cause}")]
    Service { service: String, cause: String },
    /// A port (publisher, subscriber, notifier, listener) could not be created.
    #[error("iceoryx2 port on `{service}`: {cause}")]
    Port { service: String, cause: String },
    /// Another pipeline with the same run id is alive on this host.
    #[error("run id `{0}` is already in use by a live pipeline on this host; stop it or choose another RUN_ID")]
    RunIdInUse(String),
    /// No env-server announced itself for the run in time.
    #[error("no env-server for run `{run_id}` within {seconds} s: start env-server with the same --run-id first (make run starts the pipeline)")]
    NoEnvServer { run_id: String, seconds: f64 },
    /// The env-server's announcement was malformed.
    #[error("the env-server's announcement was refused: {0}")]
    BadEnvInfo(String),
    /// SIGINT or SIGTERM arrived while waiting.
    #[error("interrupted")]
    Interrupted,
    /// A run id that cannot be part of a service name.
    #[error("invalid run id `{0}`: use 1-64 characters from [A-Za-z0-9_.-]")]
    BadRunId(String),
}
